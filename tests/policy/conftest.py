"""Fixtures of the policy tests: one thread, synthetic demonstrations."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

import torch  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def demos():
    from policy_synth import make_demos

    return make_demos(n_episodes=4, length=40, seed=0)
