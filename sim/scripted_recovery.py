"""Demonstrations that show recovery: DART-style disturbances in the executed motion.

DART (Laskey et al., CoRL 2017) injects noise into the controls a demonstrator's robot
*executes* while the dataset keeps the demonstrator's own commands as labels, so the
recording visits the off-nominal states a learner will drift into and labels them with the
demonstrator's correction. Here (`docs/sim.md`, "Demonstrations that show recovery"):

* `Disturbance(level)` adds to the executed translation of every step a Gaussian
  ``level * 0.5 mm`` per axis (``* 0.3`` in contact stages), and, with probability
  ``min(level, 1)``, one lateral shove of ``3-5 mm`` over the first two steps of the first
  insertion: the pin lands beside the bore and presses on the strip, the state that stops the
  learned policies (docs/policy.md, "What stops it").
* `RecoveryDemonstrator` is the scripted teleoperator (`sim/scripted.py`) with the correction a
  human makes there: it descends straight down after aligning; when the pin stops above the
  rim while it still pushes (it "feels it stop"), it lifts 6 mm, re-aligns over the bore and
  descends again; a repeated stop adds a small spiral search offset (0.6 mm per retry) to the
  re-alignment, where a human would wiggle.
* `run_disturbed_episode` records ``state`` at each step and the demonstrator's command as
  the ``action`` label; the executed action is label + disturbance, never recorded as a label.

Level 0 is the undisturbed recovery demonstrator (no shove, no noise). The original
`ScriptedDemonstrator` and the shipped `seen-n15-seed0` recording are untouched.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpreg.sim.scripted import ScriptedDemonstrator

# Stages in contact with the strip or the plug (the disturbance and tremor are smaller there).
CONTACT_STAGES = ("descend", "close", "align", "insert", "recover_lift")
BLOCK_STEPS = 2  # consecutive stalled steps above the rim that count as "it stopped"
MAX_RETRIES = 6  # insertion attempts before the demonstrator keeps pushing (attempt fails)


@dataclass(frozen=True)
class Disturbance:
    """The executed-motion disturbance of a recording; ``level`` scales all of it."""

    level: float = 1.0
    noise_m: float = 0.0005  # per-step Gaussian std of the executed translation at level 1
    contact_factor: float = 0.3  # noise factor in the contact stages
    miss_m: tuple[float, float] = (0.003, 0.005)  # lateral shove at the first insertion
    miss_steps: int = 2  # the shove is spread over this many steps

    def __post_init__(self) -> None:
        if not (self.level >= 0 and math.isfinite(self.level)):
            raise ValueError(f"disturbance level must be a finite number >= 0, got {self.level}")

    @property
    def miss_prob(self) -> float:
        """Probability of the insertion shove in an episode."""
        return min(float(self.level), 1.0)


@dataclass
class DisturbanceState:
    """Per-episode draws of a `Disturbance` (seeded by the episode seed)."""

    spec: Disturbance
    rng: np.random.Generator
    shove: np.ndarray = field(default_factory=lambda: np.zeros(3))
    shove_left: int = 0
    shoved: bool = False

    @classmethod
    def start(cls, spec: Disturbance, seed: int) -> DisturbanceState:
        """Episode draws from the stream ``[seed, 11]`` (env: 0 and 1, demonstrator: 7)."""
        return cls(spec, np.random.default_rng([int(seed), 11]))

    def sample(self, stage: str, insert_attempt: int) -> np.ndarray:
        """The translation (m) added to this step's executed action."""
        s = self.spec
        if s.level == 0:
            return np.zeros(3)
        factor = s.contact_factor if stage in CONTACT_STAGES else 1.0
        d = self.rng.normal(0.0, s.noise_m * s.level * factor, 3)
        if stage == "insert" and insert_attempt == 0 and not self.shoved:
            self.shoved = True
            if self.rng.random() < s.miss_prob:
                ang = self.rng.uniform(0, 2 * math.pi)
                mag = self.rng.uniform(*s.miss_m)
                self.shove = np.array([math.cos(ang), math.sin(ang), 0.0]) * mag / s.miss_steps
                self.shove_left = s.miss_steps
        if self.shove_left > 0:
            self.shove_left -= 1
            d = d + self.shove
        return d


class RecoveryDemonstrator(ScriptedDemonstrator):
    """The scripted teleoperator that lifts, re-aligns and re-descends when the pin stops."""

    def reset(self, obs: dict, info: dict) -> None:
        """Start an episode (see `ScriptedDemonstrator.reset`)."""
        super().reset(obs, info)
        self.insert_attempt = 0
        self.recoveries = 0
        self.blocked = 0
        self.last_tip_z: float | None = None
        self.search = np.zeros(3)

    def _stalled(self, info: dict, tip_z: float, strip_top: float) -> bool:
        """The pin rests on the strip beside the bore: above the rim and no longer descending."""
        depth = float(info["contact"]["target_depth_m"])
        moved = None if self.last_tip_z is None else self.last_tip_z - tip_z
        self.last_tip_z = tip_z
        above_rim = depth < 0.001 and tip_z < strip_top + 0.0015
        stuck = above_rim and moved is not None and moved < 0.0003 and self.t_stage > 2
        self.blocked = self.blocked + 1 if stuck else 0
        return self.blocked >= BLOCK_STEPS and self.insert_attempt < MAX_RETRIES

    def act(self, obs: dict, info: dict) -> np.ndarray:
        """The demonstrator's command for this step (the recorded label)."""
        if self.stage not in ("align", "insert", "recover_lift"):
            return super().act(obs, info)
        st, pv = self.style, info["privileged"]
        pin = pv["geometry"]["pin_length"]
        strip_top = float(pv["target_pos"][2])
        offset = obs["state"][:3] - pv["plug_tip"]  # tcp relative to the pin tip
        self.t_stage += 1
        self.step_i += 1
        if self.stage == "align":  # fine alignment 6 mm above the strip (+ search offset)
            goal = np.array([*pv["target_pos"][:2], strip_top + 0.006]) + offset + self.search
            dp, rem = self._move(goal, 0.3 * st.speed_mps, False)
            if rem == 0.0 and self.t_stage > 8:
                self._next_stage("insert")
                self.last_tip_z, self.blocked = None, 0
            return self._emit(dp, 0.0, 1.0, False)
        if self.stage == "insert":  # straight down; lift when it stops beside the bore
            if self._stalled(info, float(pv["plug_tip"][2]), strip_top):
                self.recoveries += 1
                self.insert_attempt += 1
                k = self.insert_attempt
                r = 0.0006 * (k - 1)
                self.search = np.array([r * math.cos(2.4 * k), r * math.sin(2.4 * k), 0.0])
                self._next_stage("recover_lift")
                self.lift_to = float(pv["plug_tip"][2]) + offset[2] + 0.006
            else:
                goal = self.p_cmd.copy()
                goal[2] = strip_top - pin - 0.006 + offset[2]
                dp, _ = self._move(goal, st.insert_speed_mps, False)
                return self._emit(dp, 0.0, 1.0, False)
        # recover_lift: straight up 6 mm from where it stopped, then re-align
        goal = np.array([*self.p_cmd[:2], self.lift_to])
        dp, rem = self._move(goal, 0.3 * st.speed_mps, False)
        if rem == 0.0 and self.stage == "recover_lift" and self.t_stage > 1:
            self._next_stage("align")
        return self._emit(dp, 0.0, 1.0, False)


def run_disturbed_episode(
    env,
    seed: int,
    disturbance: Disturbance,
    demonstrator: RecoveryDemonstrator | None = None,
    record: bool = False,
    trace: list[dict[str, Any]] | None = None,
):
    """One recovery-demonstrator episode under ``disturbance``; returns (outcome, states,
    labels, images) like `sim.scripted.run_episode`. ``trace`` (a list) receives one dict per
    step: stage, label, executed action, and the pin's relation to the target bore."""
    demo = demonstrator or RecoveryDemonstrator(seed, policy_hz=env.config.policy_hz)
    dist = DisturbanceState.start(disturbance, seed)
    obs, info = env.reset(seed)
    demo.reset(obs, info)
    states, labels, images = [], [], []
    while True:
        label = demo.act(obs, info)
        d = dist.sample(demo.stage, demo.insert_attempt)
        executed = label.copy()
        executed[:3] += d.astype(label.dtype)
        demo.p_cmd = demo.p_cmd + d  # the hand is where the executed command put it
        if record:
            states.append(obs["state"])
            labels.append(label)
            if "image" in obs:
                images.append(obs["image"])
        if trace is not None:
            c = info["contact"]
            trace.append(
                {
                    "stage": demo.stage,
                    "insert_attempt": demo.insert_attempt,
                    "label": label,
                    "executed": executed,
                    "lateral_m": c["target_lateral_m"],
                    "depth_m": c["target_depth_m"],
                    "wrist_force_n": c["wrist_force_n"],
                    "tip_z": float(info["privileged"]["plug_tip"][2]),
                    "strip_top": float(info["privileged"]["target_pos"][2]),
                    "state": obs["state"],
                }
            )
        obs, _, term, trunc, info = env.step(executed)
        if term or trunc:
            return info["outcome"], states, labels, images
