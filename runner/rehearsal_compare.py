"""The rehearsal's equivalence check: a deterministic policy on both paths, and their comparison.

- :class:`ScriptedStatePolicy`: the sim's scripted demonstrator acting from the observation
  alone (so it runs on both paths), a deterministic policy for equivalence checks.
- :func:`sim_twin`, :class:`Comparison`, :func:`run_pair`: the sim runner on the same spec as
  the real path on the simulator, and the comparison of the two (its statistics:
  ``analysis.rehearsal_stats``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpreg.ledger.errors import MpregError
from mpreg.runner.plan import TrialSpec
from mpreg.sim.observation import state_names

# ---------------------------------------------------------------------- a deterministic policy
_STATE_INDEX = {n: i for i, n in enumerate(state_names(privileged=True))}


class ScriptedStatePolicy:
    """The sim's scripted demonstrator, acting from the privileged state vector only.

    ``reset(seed)`` / ``act(obs)`` as a :class:`PolicyRunner`. The poses it needs (sockets,
    plug) are read from the state, so on the real path they are the calibration's and the plug
    tracker's estimates; "grasped" is judged from the gripper opening (closed on something
    about the plug's width, plug within 1.5 cm of the TCP). ``geometry`` is the cell's
    (``CellGeometry`` fields; the demonstrator uses the plug height and pin length).
    """

    def __init__(self, geometry: dict[str, float], policy_hz: int = 10) -> None:
        self.geometry = dict(geometry)
        self.policy_hz = int(policy_hz)
        self.demo: Any = None
        self.seed = 0

    @classmethod
    def for_spec(cls, spec: TrialSpec) -> ScriptedStatePolicy:
        from dataclasses import asdict

        from mpreg.sim.conditions import make_condition

        cond = make_condition(spec.condition, spec.env.get("condition_overrides") or {})
        return cls(asdict(cond.geometry()), int(spec.env.get("policy_hz", 10)))

    def reset(self, seed: int | None = None) -> None:
        from mpreg.sim.scripted import ScriptedDemonstrator

        self.seed = int(seed or 0)
        self.demo = ScriptedDemonstrator(self.seed, policy_hz=self.policy_hz)
        self._started = False

    def _info(self, state: np.ndarray) -> dict[str, Any]:
        from mpreg.sim import spaces

        s = np.asarray(state, dtype=float)
        at = _STATE_INDEX
        g = self.geometry
        plug = s[at["plug_x"] : at["plug_x"] + 3]
        plug_rot = spaces.matrix_from_rot6d(s[at["plug_r11"] : at["plug_r11"] + 6])
        tip = plug + plug_rot @ np.array([0.0, 0.0, -g["pin_length"]])
        grip = plug + plug_rot @ np.array([0.0, 0.0, g["plug_height"] / 2])
        opening = float(s[at["gripper_opening"]])
        grasped = (
            2 * g["plug_half_y"] - 0.006 < opening < 2 * g["plug_half_y"] + 0.002
            and float(np.linalg.norm(s[:3] - grip)) < 0.015
        )
        src, tgt = at["source_x"], at["target_x"]
        privileged = {
            "source_pos": s[src : src + 3].copy(),
            "source_yaw": math.atan2(s[at["source_sin_yaw"]], s[at["source_cos_yaw"]]),
            "target_pos": s[tgt : tgt + 3].copy(),
            "target_yaw": math.atan2(s[at["target_sin_yaw"]], s[at["target_cos_yaw"]]),
            "plug_pos": plug.copy(),
            "plug_tip": tip,
            "geometry": g,
        }
        return {"privileged": privileged, "grasped": bool(grasped)}

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        state = obs["state"]
        if len(state) < len(_STATE_INDEX):
            raise MpregError("the scripted policy needs the privileged state (obs_mode state)")
        info = self._info(state)
        if not self._started:
            self.demo.reset(obs, info)
            self._started = True
        return self.demo.act(obs, info)


# ---------------------------------------------------------------------- the sim twin


def sim_twin(spec: TrialSpec, policy: Any) -> dict[str, Any]:
    """The sim runner's trial for ``spec`` with this policy (``run_sim_trial`` without the
    checkpoint), as a ledger record (``runner="sim"``)."""
    from mpreg.runner.sim_trial import _env_for, outcome_record, rollout

    outcome = rollout(policy, _env_for(spec.env), spec.seed)
    return outcome_record(spec, outcome, "", "", runner="sim")


def outcome_of(record: dict[str, Any]) -> tuple[bool, bool, str | None, str]:
    """(success, abort, abort reason, phase reached) of a trial record."""
    return (bool(record["success"]), bool(record["abort"]), record.get("abort_reason"),
            str(record.get("phase_reached")))  # fmt: skip


# ---------------------------------------------------------------------- comparison
@dataclass
class Comparison:
    """The sim runner against the real path on the simulator, trial by trial."""

    pairs: list[tuple[dict[str, Any], dict[str, Any]]] = field(default_factory=list)

    def add(self, sim: dict[str, Any], rehearsal: dict[str, Any]) -> None:
        self.pairs.append((sim, rehearsal))

    def differing(self) -> list[int]:
        """Indices of the pairs whose outcomes differ."""
        return [i for i, (a, b) in enumerate(self.pairs) if outcome_of(a) != outcome_of(b)]

    def summary(self) -> dict[str, Any]:
        """Counts, the success difference and each metric on both paths, and the differing
        outcomes (statistics: ``analysis.rehearsal_stats``)."""
        from mpreg.analysis.rehearsal_stats import metric_comparison, success_difference
        from mpreg.ledger.vocabulary import METRICS

        n = len(self.pairs)
        ks = sum(bool(a["success"]) for a, _ in self.pairs)
        kr = sum(bool(b["success"]) for _, b in self.pairs)
        out: dict[str, Any] = {"trials": n, "sim_successes": ks, "rehearsal_successes": kr,
                               "outcome_agreement": n - len(self.differing())}  # fmt: skip
        if n:
            out["success_difference"] = success_difference(kr, ks, n)
        out["metrics"] = {
            m: metric_comparison([p[0][m] for p in self.pairs], [p[1][m] for p in self.pairs])
            for m in METRICS
        }
        out["differences"] = [
            {"seed": self.pairs[i][0]["seed"], "condition": self.pairs[i][0]["condition"],
             "sim": list(outcome_of(self.pairs[i][0])),
             "rehearsal": list(outcome_of(self.pairs[i][1]))}
            for i in self.differing()
        ]  # fmt: skip
        return out


def run_pair(
    specs: Sequence[TrialSpec],
    fn: Any,
    policy_for: Callable[[TrialSpec], Any],
) -> Comparison:
    """Each spec through the sim runner and through ``fn`` (the real path on the simulator),
    with a fresh policy from ``policy_for`` each time; the comparison (nothing is logged)."""
    cmp = Comparison()
    for spec in specs:
        sim = sim_twin(spec, policy_for(spec))
        fn.policy_loader = lambda _s, spec=spec: policy_for(spec)
        cmp.add(sim, fn(spec))
    return cmp
