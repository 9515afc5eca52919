"""Scripted demonstrator that imitates a teleoperator (acts through the 11-D action).

Deliberately not minimum-jerk profiled: each segment is driven with piecewise-constant
speeds that change abruptly at random times (seeded), with short pauses (hesitations), a
deliberate aiming error followed by a corrective sub-movement on the approach and on the
transfer, and small band-limited tremor on every increment. It reads the ground-truth poses
from ``info["privileged"]`` (a human operator sees the cell).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mpreg.sim import spaces


@dataclass
class TeleopStyle:
    """Magnitudes of the imitated operator's variability."""

    speed_mps: float = 0.05  # nominal free-space speed
    speed_jitter: float = 0.4  # speed factor uniform in [1 - j, 1 + j], redrawn at random times
    speed_change_s: tuple[float, float] = (0.4, 1.5)
    hesitation_prob: float = 0.04  # per policy step, in free-space segments
    hesitation_s: tuple[float, float] = (0.2, 0.6)
    max_hesitations: int = 3
    aim_error_m: tuple[float, float] = (0.004, 0.010)  # first aim misses by this much
    tremor_m: float = 0.0004  # per-step tremor std (AR(1), 0.7)
    insert_speed_mps: float = 0.008


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class ScriptedDemonstrator:
    """Call :meth:`reset` with the reset ``info``, then :meth:`act` each step."""

    def __init__(self, seed: int = 0, style: TeleopStyle | None = None, policy_hz: int = 10):
        self.style = style or TeleopStyle()
        self.seed = int(seed)
        self.hz = policy_hz

    def reset(self, obs: dict, info: dict) -> None:
        self.rng = np.random.default_rng([self.seed, 7])
        self.p_cmd = np.asarray(obs["state"][:3], dtype=float).copy()
        r = spaces.matrix_from_rot6d(obs["state"][3:9])
        self.yaw_cmd = math.atan2(r[1, 0], r[0, 0])
        self.stage = "approach"
        self.t_stage = 0
        self.gripper = 0.0
        self.tremor = np.zeros(3)
        self.speed_factor = 1.0
        self.next_speed_change = 0
        self.pause = 0
        self.hesitations = 0
        self.corrected = False
        self.aim = self._aim_error()
        self.grasp_tries = 0
        self.step_i = 0

    def _aim_error(self) -> np.ndarray:
        lo, hi = self.style.aim_error_m
        ang = self.rng.uniform(0, 2 * math.pi)
        mag = self.rng.uniform(lo, hi)
        return np.array([mag * math.cos(ang), mag * math.sin(ang), 0.0])

    def _next_stage(self, name: str) -> None:
        self.stage = name
        self.t_stage = 0
        self.corrected = False
        self.aim = self._aim_error()

    def _move(self, goal: np.ndarray, speed: float, free_space: bool) -> tuple[np.ndarray, float]:
        """Translation increment toward goal; returns (dp, remaining distance)."""
        st = self.style
        if self.step_i >= self.next_speed_change:
            self.speed_factor = self.rng.uniform(1 - st.speed_jitter, 1 + st.speed_jitter)
            self.next_speed_change = self.step_i + int(
                self.rng.uniform(*st.speed_change_s) * self.hz
            )
        if self.pause > 0:
            self.pause -= 1
            return np.zeros(3), float(np.linalg.norm(goal - self.p_cmd))
        if (
            free_space
            and self.hesitations < st.max_hesitations
            and self.rng.random() < st.hesitation_prob
        ):
            self.hesitations += 1
            self.pause = int(self.rng.uniform(*st.hesitation_s) * self.hz)
        delta = goal - self.p_cmd
        dist = float(np.linalg.norm(delta))
        step = speed * self.speed_factor / self.hz
        if dist <= step:
            return delta, 0.0
        return delta * (step / dist), dist - step

    def _yaw_step(self, goal_yaw: float) -> float:
        # Fingers are symmetric: aim for the nearest equivalent yaw (mod pi).
        e = _wrap(goal_yaw - self.yaw_cmd)
        if abs(e) > math.pi / 2:
            e = _wrap(e - math.copysign(math.pi, e))
        return float(np.clip(e, -0.06, 0.06))

    def act(self, obs: dict, info: dict) -> np.ndarray:
        st, pv = self.style, info["privileged"]
        geom = pv["geometry"]
        ph, pin = geom["plug_height"], geom["pin_length"]
        strip_top = float(pv["target_pos"][2])
        self.t_stage += 1
        self.step_i += 1
        compliance, dyaw = 0.0, 0.0
        dp = np.zeros(3)
        free = True
        s = self.stage
        if s == "approach":
            grip = pv["plug_pos"] + np.array([0.0, 0.0, ph / 2])
            goal = grip + np.array([0.0, 0.0, 0.06]) + (0 if self.corrected else self.aim)
            dp, rem = self._move(goal, st.speed_mps, True)
            dyaw = self._yaw_step(pv["source_yaw"])
            if rem == 0.0 and abs(dyaw) < 1e-3:
                if self.corrected:
                    self._next_stage("descend")
                else:
                    self.corrected = True
        elif s == "descend":
            goal = pv["plug_pos"] + np.array([0.0, 0.0, ph / 2])
            dp, rem = self._move(goal, 0.6 * st.speed_mps, False)
            if rem == 0.0 and self.t_stage > 3:
                self._next_stage("close")
        elif s == "close":
            self.gripper = 1.0
            free = False
            if info["grasped"] and self.t_stage >= 6:
                self._next_stage("lift")
            elif self.t_stage > 15:  # missed: reopen, go up a little and retry
                self.gripper = 0.0
                self.grasp_tries += 1
                self._next_stage("approach")
        elif s == "lift":
            goal = np.array([*self.p_cmd[:2], strip_top + pin + ph / 2 + 0.04])
            dp, rem = self._move(goal, 0.7 * st.speed_mps, False)
            if rem == 0.0:
                self._next_stage("transfer")
        elif s == "transfer":
            offset = obs["state"][:3] - pv["plug_tip"]  # tcp relative to the pin tip
            hover = np.array([*pv["target_pos"][:2], strip_top + 0.012]) + offset
            goal = hover + (0 if self.corrected else 2 * self.aim)
            goal[2] = max(goal[2], self.p_cmd[2]) if not self.corrected else goal[2]
            dp, rem = self._move(goal, st.speed_mps, True)
            dyaw = self._yaw_step(pv["target_yaw"])
            if rem == 0.0:
                if self.corrected and self.t_stage > 5:
                    self._next_stage("align")
                else:
                    self.corrected = True
        elif s == "align":
            # Fine alignment of the pin tip over the bore, 6 mm above the strip.
            offset = obs["state"][:3] - pv["plug_tip"]
            goal = np.array([*pv["target_pos"][:2], strip_top + 0.006]) + offset
            dp, rem = self._move(goal, 0.3 * st.speed_mps, False)
            compliance = 1.0
            if rem == 0.0 and self.t_stage > 8:
                self._next_stage("insert")
        elif s == "insert":
            compliance = 1.0
            free = False
            offset = obs["state"][:3] - pv["plug_tip"]
            goal = np.array([*pv["target_pos"][:2], strip_top - pin - 0.006]) + offset
            goal[:2] = self.p_cmd[:2] + 0.3 * (goal[:2] - self.p_cmd[:2])
            dp, _ = self._move(goal, st.insert_speed_mps, False)
        return self._emit(dp, dyaw, compliance, free)

    def _emit(self, dp: np.ndarray, dyaw: float, compliance: float, free: bool) -> np.ndarray:
        """Tremor (band-limited, smaller in contact), command bookkeeping and the 11-D action."""
        st = self.style
        self.tremor = 0.7 * self.tremor + self.rng.normal(0, st.tremor_m, 3)
        dp = dp + self.tremor * (1.0 if free else 0.3)
        self.p_cmd = self.p_cmd + dp
        self.yaw_cmd += dyaw
        c, sn = math.cos(dyaw), math.sin(dyaw)
        drot = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
        return spaces.make_action(dp, drot, self.gripper, compliance)


def run_episode(
    env, seed: int, demonstrator: ScriptedDemonstrator | None = None, record: bool = False
):
    """Run one scripted episode; returns (outcome, states, actions, images)."""
    demo = demonstrator or ScriptedDemonstrator(seed, policy_hz=env.config.policy_hz)
    obs, info = env.reset(seed)
    demo.reset(obs, info)
    states, actions, images = [], [], []
    while True:
        a = demo.act(obs, info)
        if record:
            states.append(obs["state"])
            actions.append(a)
            if "image" in obs:
                images.append(obs["image"])
        obs, _, term, trunc, info = env.step(a)
        if term or trunc:
            return info["outcome"], states, actions, images
