"""Pins: trial outcomes and demonstration bytes stay exactly as they were before the cell
became a Gymnasium env. `golden_pins.json` was written by this file's `compute()` on the env
as it stood then (`python tests/sim/test_sim_pins.py` prints the current values)."""

from __future__ import annotations

import hashlib
import json
import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

SCRIPTED = [("seen", 0), ("seen", 1), ("geometry", 0), ("pose", 2), ("lighting", 3)]
RANDOM = [("seen", 0), ("pose", 1), ("seen", 2)]


def _num(v: Any) -> Any:
    """Floats as exact hex (so a last-bit change shows), everything else as JSON has it."""
    if isinstance(v, float):
        return "nan" if math.isnan(v) else float(v).hex()
    if isinstance(v, dict):
        return {k: _num(x) for k, x in sorted(v.items())}
    if isinstance(v, list | tuple):
        return [_num(x) for x in v]
    return v


def outcome_fingerprint(outcome: Any, states: list[np.ndarray] | None = None) -> str:
    """sha256 of a trial outcome (success, abort, phase, metrics, drawn condition values) and
    of the states seen."""
    doc = {
        "success": outcome.success,
        "aborted": outcome.aborted,
        "abort_reason": outcome.abort_reason,
        "phase_reached": outcome.phase_reached,
        "metrics": _num(dict(outcome.metrics)),
        "condition_params": _num(dict(outcome.condition_params)),
    }
    h = hashlib.sha256(json.dumps(doc, sort_keys=True).encode())
    for s in states or []:
        h.update(np.ascontiguousarray(s).tobytes())
    return h.hexdigest()


class SeededRandomPolicy:
    """A smoke policy: small seeded random increments, gripper and compliance flips."""

    def reset(self, seed: int) -> None:
        """Start the episode's random stream."""
        self.rng = np.random.default_rng([int(seed), 99])

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """One 11-D action: up to 1 cm per step, identity rotation, random codes."""
        from mpreg.sim import spaces

        a = spaces.make_action(self.rng.uniform(-0.01, 0.01, 3))
        a[spaces.GRIPPER] = float(self.rng.uniform() > 0.7)
        a[spaces.COMPLIANCE] = float(self.rng.uniform() > 0.5)
        return a


def compute() -> dict[str, str]:
    """Every pinned fingerprint, by name."""
    from mpreg.runner.sim_trial import rollout
    from mpreg.sim.demos import record_demos
    from mpreg.sim.env import InsertionEnv
    from mpreg.sim.scripted import run_episode

    out: dict[str, str] = {}
    for cond, seed in SCRIPTED:
        env = InsertionEnv(condition=cond)
        outcome, states, _a, _i = run_episode(env, seed, record=True)
        out[f"scripted/{cond}/{seed}"] = outcome_fingerprint(outcome, states)
        env.close()
    for cond, seed in RANDOM:
        env = InsertionEnv(condition=cond, task_budget_s=4.0)
        out[f"random/{cond}/{seed}"] = outcome_fingerprint(rollout(SeededRandomPolicy(), env, seed))
        env.close()
    env = InsertionEnv(condition="lighting", obs_mode="image", image_size=32, task_budget_s=2.0)
    outcome, states, _a, images = run_episode(env, 5, record=True)
    out["scripted-image/lighting/5"] = outcome_fingerprint(outcome, states + images)
    env.close()
    with tempfile.TemporaryDirectory() as tmp:
        out["demos/n2/seed0"] = record_demos(f"{tmp}/ds", n=2, seed=0).sha256
    return out


GOLDEN = Path(__file__).with_name("golden_pins.json")


def test_outcomes_and_demo_bytes_match_the_pins():
    """Every scripted, random-policy and image-mode rollout and the demo hash are unchanged."""
    golden = json.loads(GOLDEN.read_text())
    now = compute()
    assert set(now) == set(golden)
    changed = [k for k in golden if now[k] != golden[k]]
    assert not changed, f"changed since pinned: {changed}"


if __name__ == "__main__":
    print(json.dumps(compute(), indent=2, sort_keys=True))
