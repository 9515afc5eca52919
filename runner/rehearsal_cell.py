"""The simulated cell's side of a rehearsal: the operator's calibration and the scripted operator.

- :func:`measure_calibration` / :func:`write_calibration`: the calibration JSON measured from
  the sim cell, with a configurable measurement error (the operator's touch-off is never
  exact).
- :class:`RehearsalOperator`: a scripted operator answering the real prompts from what it sees
  in the cell (:meth:`SimAuboCell.truth`).
- :func:`cell_placer`: the operator's reset on the simulator, checked against the setup shown.

Used by ``runner.rehearsal``; nothing here is evidence of how the real controller behaves.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from mpreg.ledger.errors import MpregError
from mpreg.runner.operator import OperatorConsole
from mpreg.runner.plan import TrialSpec
from mpreg.runner.sim_aubo import SimAuboCell
from mpreg.sim.outcome import ABORT_REASONS


# ---------------------------------------------------------------------- calibration
def measure_calibration(
    cell: SimAuboCell,
    error_m: float = 0.0,
    error_rad: float = 0.0,
    seed: int = 0,
    condition: str = "seen",
) -> dict[str, Any]:
    """The calibration JSON (docs/real-robot.md) measured from the cell at the nominal mark.

    Socket positions and yaws are read from the model; each measured coordinate gets an
    independent normal error of ``error_m`` (m; x, y, z) and each yaw one of ``error_rad``
    (seeded by ``seed``). The gripper's open and closed-on-the-plug openings are measured on
    the sim fingers."""
    import mujoco

    from mpreg.sim.conditions import NOMINAL_STRIP_X, NOMINAL_STRIP_Y
    from mpreg.sim.model import FINGER_MAX_OPEN

    cell.place({"condition": condition}, 0)
    env = cell.env
    m = env.model
    strip = np.array([NOMINAL_STRIP_X, NOMINAL_STRIP_Y, 0.0])
    rng = np.random.default_rng([int(seed), 41])

    def noisy(p: np.ndarray) -> list[float]:
        return [float(v) for v in p + rng.normal(0.0, float(error_m), 3)]

    socks = {}
    for name, site in (("source", env._src_site), ("target", env._tgt_site)):
        if int(m.site_bodyid[site]) != int(env._strip):
            raise MpregError(f"the {name} socket site is not on the strip body")
        socks[name] = {"pos": noisy(strip + m.site_pos[site]),
                       "yaw": float(rng.normal(0.0, float(error_rad)))}  # fmt: skip
    g = env.geometry
    closed = _closed_opening(cell, condition)
    cell.place({"condition": condition}, 0)
    return {
        "source_socket": socks["source"],
        "target_socket": socks["target"],
        "strip": {"pos": noisy(strip)},
        "seat_lateral_m": float(g.bore_half + 0.001),
        "grasp_radius_m": 0.05,
        "gripper": {
            "output": cell.gripper_output,
            "close_value": cell.close_value,
            "open_m": float(2 * FINGER_MAX_OPEN),
            "closed_m": closed,
        },  # fmt: skip
        "camera": {"device": "sim wrist_cam"},
        "tare_wrench": True,
        "measured_from": "simulator (mpreg.runner.sim_aubo), not a robot cell",
        "measurement_error": {
            "position_m": float(error_m),
            "yaw_rad": float(error_rad),
            "seed": int(seed),
        },  # fmt: skip
        "mujoco": mujoco.__version__,
    }


def _closed_opening(cell: SimAuboCell, condition: str) -> float:
    """Finger opening with the plug held (the scripted demonstrator's first grasp, seed 0)."""
    from mpreg.sim.scripted import ScriptedDemonstrator

    env = cell.env
    obs, info = env.reset(0)
    demo = ScriptedDemonstrator(0, policy_hz=env.config.policy_hz)
    demo.reset(obs, info)
    for _ in range(400):
        obs, _r, term, trunc, info = env.step(demo.act(obs, info))
        if info["grasped"] or term or trunc:
            break
    if not info["grasped"]:
        raise MpregError(f"could not measure the gripper on the plug ({condition} cell)")
    for _ in range(5):  # let the fingers settle on the plug
        obs, _r, term, trunc, info = env.step(demo.act(obs, info))
    return round(float(obs["state"][15]), 5)


def write_calibration(calib: dict[str, Any], path: str | Path) -> str:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(calib, indent=2) + "\n")
    return str(p)


# ---------------------------------------------------------------------- the scripted operator
class RehearsalOperator(OperatorConsole):
    """A scripted operator: answers the real prompts with what it sees in the sim cell.

    The outcome is the sim's judgement of the trial (seated for the dwell time, the first
    abort event, the phase reached), as a careful operator would enter it. Every prompt and
    answer is kept in ``transcript``.
    """

    def __init__(self, cell: SimAuboCell, out: TextIO | None = None, blinded: bool = True):
        super().__init__(input_fn=self._answer, out=out, blinded=blinded)
        self.cell = cell
        self.transcript: list[tuple[str, str]] = []
        self._prompt = ""

    def ask(self, prompt: str) -> str:
        self._prompt = prompt
        answer = super().ask(prompt)
        self.transcript.append((prompt, answer))
        return answer

    def _answer(self, _shown: str = "") -> str:
        answer = self._decide(self._prompt, self.cell.truth())
        self.say(f"{answer}   [scripted operator]")  # shown where a person's typing would be
        return answer

    @staticmethod
    def _decide(prompt: str, truth: dict[str, Any]) -> str:
        if prompt.startswith("Outcome"):
            if truth["success"]:
                return "s"
            return "a" if truth["abort_reason"] else "f"
        if prompt.startswith("Abort reason"):
            reason = truth["abort_reason"] or "unknown"
            if reason in ABORT_REASONS:
                return str(ABORT_REASONS.index(reason) + 1)
            return reason
        if prompt.startswith("Phase reached"):
            return truth["phase"] if truth["phase"] != "done" else "insert"
        return ""  # reset confirmed, trial ended, no note


def cell_placer(cell: SimAuboCell) -> Callable[[TrialSpec, dict[str, Any]], None]:
    """The operator's reset on the simulator: place the cell for the trial and check that it
    matches the setup shown to the operator (strip offsets from the nominal mark)."""
    from mpreg.sim.conditions import NOMINAL_STRIP_X, NOMINAL_STRIP_Y

    def place(spec: TrialSpec, drawn: dict[str, Any]) -> None:
        strip = cell.place(spec.env, spec.seed)
        shown = (NOMINAL_STRIP_X + drawn["strip_dx_m"], NOMINAL_STRIP_Y + drawn["strip_dy_m"],
                 drawn["strip_yaw"])  # fmt: skip
        placed = (strip["x"], strip["y"], strip["yaw"])
        if max(abs(a - b) for a, b in zip(shown, placed, strict=True)) > 1e-9:
            raise MpregError(
                f"the setup shown to the operator ({shown}) differs from the cell the trial "
                f"seed draws ({placed})"
            )

    return place
