"""The operator in the loop of a real-robot run: show the slot, confirm the reset, ask the outcome.

Everything goes to ``out`` (stderr by default: stdout carries the run's JSON) and every answer
comes from ``input_fn`` (``input`` by default; tests pass a scripted one). When the run is
blinded the operator sees the slot's blinding code, never the setting name, checkpoint file
or hash.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TextIO

from mpreg.ledger.errors import MpregError
from mpreg.ledger.vocabulary import PHASES
from mpreg.runner.plan import TrialSpec
from mpreg.sim.outcome import ABORT_REASONS

InputFn = Callable[[str], str]
OUTCOMES = {"s": "success", "success": "success", "f": "failure", "failure": "failure",
            "a": "abort", "abort": "abort"}  # fmt: skip


@dataclass
class OperatorOutcome:
    """What the operator recorded for one trial."""

    success: bool
    aborted: bool
    abort_reason: str | None
    phase_reached: str
    note: str | None


def slot_label(spec: TrialSpec, blinded: bool) -> str:
    """How the slot is named on screen: its blinding code when blinded, never the setting."""
    if blinded:
        if spec.blind_code:
            return f"code {spec.blind_code}"
        return f"slot {spec.slot_id}" if spec.slot_id is not None else f"trial {spec.index + 1}"
    return f"setting {spec.setting}" + (f" (code {spec.blind_code})" if spec.blind_code else "")


def setup_instructions(spec: TrialSpec) -> tuple[list[str], dict[str, Any]]:
    """Setup lines for the operator, and the values drawn (logged as the realised condition).

    The strip placement and the light are drawn from the trial seed exactly as the sim draws
    them (streams ``[seed, 0]`` and ``[seed, 1]``), as offsets from the cell's marked nominal
    strip pose, so a real trial and its sim twin share the perturbation.
    """
    import numpy as np

    from mpreg.sim.conditions import NOMINAL_STRIP_X, NOMINAL_STRIP_Y, magnitudes, make_condition

    cond = make_condition(spec.condition, spec.env.get("condition_overrides") or {})
    mags = magnitudes(cond)
    sx, sy, syaw = cond.sample_strip(np.random.default_rng([int(spec.seed), 0]))
    light = cond.sample_light(np.random.default_rng([int(spec.seed), 1]))
    dx, dy = sx - NOMINAL_STRIP_X, sy - NOMINAL_STRIP_Y
    lines = [
        f"condition: {spec.condition}",
        f"place the strip at the nominal mark offset by dx={dx * 1000:+.1f} mm, "
        f"dy={dy * 1000:+.1f} mm (robot base frame), yaw {math.degrees(syaw):+.1f} deg",
    ]
    if spec.condition == "geometry":
        lines.append(
            "use the GEOMETRY-variant plug and socket: diametral clearance "
            f"{mags['clearance_m'] * 1000:.2f} mm, pin {mags['pin_length_m'] * 1000:.0f} mm, "
            f"plug height {mags['plug_height_m'] * 1000:.0f} mm, plug half-length "
            f"{mags['plug_half_x_m'] * 1000:.0f} mm, bore depth "
            f"{mags['bore_depth_m'] * 1000:.0f} mm"
        )
    else:
        lines.append("use the nominal (demonstration) plug and socket")
    if spec.condition == "lighting":
        kd = np.asarray(light["key_dir"], dtype=float)
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, -kd[2] / np.linalg.norm(kd)))))
        az = math.degrees(math.atan2(kd[1], kd[0]))
        lines.append(
            f"key light: tilt {tilt:.0f} deg from vertical, azimuth {az:+.0f} deg, intensity "
            f"x{light.get('intensity_scale', 1.0):.2f}, colour (RGB) "
            + ", ".join(f"{c:.2f}" for c in light["key_diffuse"])
        )
    else:
        lines.append("key light: nominal (as in the demonstrations)")
    lines.append("plug seated in the SOURCE socket; gripper open; arm at the home pose")
    drawn = {"condition": spec.condition, **mags, "strip_dx_m": float(dx),
             "strip_dy_m": float(dy), "strip_yaw": float(syaw),
             "key_light_dir": [float(v) for v in light["key_dir"]],
             "key_light_diffuse": [float(v) for v in light["key_diffuse"]]}  # fmt: skip
    return lines, drawn


class OperatorConsole:
    """Prompts and answers for one real-robot session."""

    def __init__(
        self, input_fn: InputFn = input, out: TextIO | None = None, blinded: bool = True
    ) -> None:
        self.input_fn = input_fn
        self.out = out
        self.blinded = blinded

    @property
    def stream(self) -> TextIO:
        return self.out if self.out is not None else sys.stderr

    def say(self, text: str = "") -> None:
        print(text, file=self.stream, flush=True)

    def ask(self, prompt: str) -> str:
        self.stream.write(prompt)
        self.stream.flush()
        try:
            answer = self.input_fn("")
        except EOFError:
            raise MpregError("operator input ended (EOF) before the trial was recorded") from None
        return (answer or "").strip()

    def show_slot(self, spec: TrialSpec, lines: list[str]) -> None:
        self.say("")
        self.say(
            f"=== trial {spec.index + 1}: {slot_label(spec, self.blinded)}, "
            f"seed {spec.seed}" + (f", slot {spec.slot_id}" if spec.slot_id else "") + " ==="
        )
        for line in lines:
            self.say(f"  - {line}")

    def confirm_reset(self, manual: bool) -> None:
        what = "then start the robot's own program" if manual else "the policy starts on Enter"
        self.ask(f"Reset the cell as above; press Enter when ready ({what}): ")

    def wait_end(self) -> None:
        self.ask("Press Enter when the trial has ended: ")

    def ask_outcome(
        self, runner_abort: str | None = None, phase_guess: str = "start", remark: str | None = None
    ) -> OperatorOutcome:
        """Outcome, abort reason, phase reached and an optional note.

        ``runner_abort`` is an abort the runner itself triggered (the robot was stopped): it is
        recorded as such and only the phase and the note are asked.
        """
        if remark:
            self.say(f"  runner: {remark}")
        if runner_abort is not None:
            self.say(f"  the runner ABORTED the trial: {runner_abort} (robot stopped)")
            kind, reason = "abort", runner_abort
        else:
            kind = self._choose("Outcome: [s]uccess, [f]ailure or [a]bort? ", OUTCOMES)
            reason = self._abort_reason() if kind == "abort" else None
        phase = "done" if kind == "success" else self._phase(phase_guess)
        note = self.ask("Note (optional, Enter for none): ") or None
        return OperatorOutcome(
            success=kind == "success",
            aborted=kind == "abort",
            abort_reason=reason,
            phase_reached=phase,
            note=note,
        )

    def _choose(self, prompt: str, options: dict[str, str]) -> str:
        while True:
            answer = self.ask(prompt).lower()
            if answer in options:
                return options[answer]
            self.say(f"  please answer one of: {', '.join(sorted(set(options)))}")

    def _abort_reason(self) -> str:
        listing = ", ".join(f"{i}={r}" for i, r in enumerate(ABORT_REASONS, 1))
        while True:
            answer = self.ask(f"Abort reason ({listing}, or free text): ")
            if answer.isdigit() and 1 <= int(answer) <= len(ABORT_REASONS):
                return ABORT_REASONS[int(answer) - 1]
            if answer:
                return answer
            self.say("  an abort needs a reason")

    def _phase(self, guess: str) -> str:
        options = [p for p in PHASES if p != "done"]
        guess = guess if guess in options else "start"
        while True:
            answer = self.ask(f"Phase reached ({'/'.join(options)}; Enter: {guess}): ").lower()
            if not answer:
                return guess
            if answer in options:
                return answer
            self.say(f"  please answer one of: {', '.join(options)}")
