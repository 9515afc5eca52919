"""Fixtures of the policy tests: one thread, synthetic demonstrations."""

from __future__ import annotations

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def demos():
    from mpreg.policy.synthetic import make_demos

    return make_demos(n_episodes=4, length=40, seed=0)
