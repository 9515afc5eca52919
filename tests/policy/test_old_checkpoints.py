"""Checkpoints written by earlier mpreg code (committed, made with that commit's code from git
history: tests/policy/fixtures/checkpoints/*/expected.json says which and how) still load with
today's code, keep their sha256, and act as they did under the code that wrote them."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from mpreg.policy.checkpoint import FORMAT, checkpoint_sha256, load_policy, read_checkpoint

FIXTURES = sorted((Path(__file__).parent / "fixtures" / "checkpoints").glob("*/policy.pt"))


def test_every_earlier_version_is_committed():
    commits = [json.loads((p.parent / "expected.json").read_text())["commit"] for p in FIXTURES]
    assert len(commits) >= 4 and len(set(commits)) == len(commits)


@pytest.mark.parametrize("path", FIXTURES, ids=[p.parent.name for p in FIXTURES])
def test_old_checkpoint_loads_keeps_its_hash_and_acts_as_before(path):
    exp = json.loads((path.parent / "expected.json").read_text())
    assert hashlib.sha256(path.read_bytes()).hexdigest() == exp["sha256"]
    assert checkpoint_sha256(path) == exp["sha256"]
    assert read_checkpoint(path)["format"] == exp["format"] == FORMAT
    runner = load_policy(path)
    assert runner.meta["sha256"] == exp["sha256"]
    runner.reset(seed=exp["reset_seed"])
    state = np.asarray(exp["state"], dtype=np.float32)
    got = [runner.act({"state": state}).tolist() for _ in range(3)]
    # as the writing version acted (bit for bit on the machine that made them; another CPU's
    # torch kernels may round differently in the last bits)
    np.testing.assert_allclose(got, exp["actions"], rtol=0, atol=1e-5)
    assert hashlib.sha256(path.read_bytes()).hexdigest() == exp["sha256"]  # untouched
