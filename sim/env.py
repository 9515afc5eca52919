"""The unplug-transfer-insert environment: a `gymnasium.Env` (registered as
``mpreg/UnplugInsert-v0`` by ``mpreg.sim.gym_env``), the one env mpreg's runner, demo recorder
and the AUBO simulator stand-in use.

Spaces: ``observation_space`` is a ``Dict`` with ``state`` (float32 vector, names in
``state_names``) and, in image mode, ``image`` (uint8 H x W x 3 from the eye-in-hand camera);
``action_space`` is a ``Box`` of the 11-D action layout (``mpreg.sim.spaces``).
``reset(seed=...)`` is deterministic under the seed; ``reset()`` without one draws the episode
seed from the env's ``np_random`` (Gymnasium's convention). ``render_mode="rgb_array"`` makes
``render()`` return the eye-in-hand camera's frame.

Control: every policy step the 11-D action moves the commanded TCP target (see
``mpreg.sim.spaces``); the target is interpolated linearly at the controller rate and tracked
by a Cartesian impedance controller that computes the six joint torques
(``tau = J^T [K (x* - x) - D (v - v*)]``, gravity compensated, joint-velocity limits enforced
by extra damping). The torques are held over the physics substeps. Compliance code picks the
stiff or the soft gains. The grasp is made robust by a weld that is switched on when the
closed fingers hold the plug body (pads around it within tolerance) and off when the gripper
opens; the finger contacts remain physical.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium  # noqa: E402
import mujoco  # noqa: E402

from mpreg.ledger.errors import MpregError  # noqa: E402
from mpreg.ledger.vocabulary import PHASES  # noqa: E402
from mpreg.sim import spaces  # noqa: E402
from mpreg.sim.conditions import magnitudes as condition_magnitudes  # noqa: E402
from mpreg.sim.conditions import make_condition  # noqa: E402
from mpreg.sim.metrics import trial_metrics  # noqa: E402
from mpreg.sim.model import (  # noqa: E402
    FINGER_MAX_OPEN,
    JOINT_RANGE,
    TORQUE_LIMITS,
    VEL_LIMITS,
    build_model,
)
from mpreg.sim.observation import build_state, state_names  # noqa: E402
from mpreg.sim.outcome import TrialOutcome  # noqa: E402
from mpreg.sim.spaces_gym import action_space, observation_space  # noqa: E402

HOME_TCP = np.array([0.42, 0.0, 0.22])
GRASP_TOL_Y = 0.010  # m, plug centre off the fingers' midline along the closing axis
GRASP_TOL_Z = 0.010  # m, plug grip point off the pads' centre height
HOME_ROT = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # tool z down
HOME_Q_GUESS = np.array([0.0, -0.45, 1.9, 0.0, 1.5708, 0.0])


@dataclass
class EnvConfig:
    """Environment parameters (the protocol fixes them). Defaults are documented in docs/sim.md."""

    condition: str = "seen"
    obs_mode: str = "state"  # "state" (privileged state, no rendering) or "image"
    image_size: int = 96
    policy_hz: int = 10
    control_hz: int = 100
    physics_hz: int = 500
    task_budget_s: float = 25.0
    seat_tolerance_m: float = 0.003
    dwell_s: float = 0.5
    force_limit_n: float = 60.0
    workspace_low: tuple[float, float, float] = (0.15, -0.45, -0.01)
    workspace_high: tuple[float, float, float] = (0.85, 0.45, 0.60)
    condition_overrides: dict[str, Any] = field(default_factory=dict)
    # Impedance gains: translational N/m, rotational N m/rad; damping critical-ish.
    stiff_kp: float = 1500.0
    stiff_kr: float = 60.0
    soft_kp: float = 250.0
    soft_kr: float = 15.0
    max_target_lead_m: float = 0.03  # the target never leads the TCP by more than this
    max_target_lead_rad: float = 0.3
    camera: str = "wrist_cam"

    def validate(self) -> None:
        if self.obs_mode not in ("state", "image"):
            raise MpregError(f"obs_mode must be 'state' or 'image', not {self.obs_mode!r}")
        if not 1 <= self.policy_hz <= 20:
            raise MpregError("policy_hz must be within 1..20")
        if self.control_hz % self.policy_hz or self.physics_hz % self.control_hz:
            raise MpregError("rates must divide: physics_hz by control_hz by policy_hz")
        if self.image_size < 16:
            raise MpregError("image_size must be >= 16")


def _rotmat_batch(v: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    """Rotation matrices for the rotation vectors ``f * v`` (one per fraction)."""
    ang = float(np.linalg.norm(v))
    if ang < 1e-12:
        return np.broadcast_to(np.eye(3), (len(fractions), 3, 3))
    k = v / ang
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = fractions * ang
    return np.eye(3) + np.sin(a)[:, None, None] * kx + (1 - np.cos(a))[:, None, None] * (kx @ kx)


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


RENDER_MODES = ("rgb_array",)
EPISODE_SEED_MAX = 2**31 - 1  # reset() without a seed draws the episode seed below this


class InsertionEnv(gymnasium.Env):
    """Unplug the plug from the source socket, carry it, insert it into the target socket."""

    metadata: dict[str, Any] = {"render_modes": list(RENDER_MODES), "render_fps": 10}

    def __init__(
        self,
        config: EnvConfig | None = None,
        render_mode: str | None = None,
        magnitudes: dict[str, Any] | None = None,
        **overrides: Any,
    ) -> None:
        """Build the cell for a condition; ``magnitudes`` (the condition's named magnitudes,
        as a protocol declares them) is ``condition_overrides`` under Gymnasium's kwargs."""
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise MpregError(
                f"render_mode must be one of {RENDER_MODES} or None, not {render_mode!r}"
            )
        if magnitudes is not None:
            overrides["condition_overrides"] = dict(magnitudes)
        cfg = config or EnvConfig()
        if overrides:
            cfg = EnvConfig(**{**asdict(cfg), **overrides})
        cfg.validate()
        self.config = cfg
        self.condition = make_condition(cfg.condition, cfg.condition_overrides)
        self.geometry = self.condition.geometry()
        self._geometry_dict = asdict(self.geometry)  # fixed per condition: built once
        self.model = build_model(self.geometry, cfg.physics_hz)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._n_sub = cfg.physics_hz // cfg.control_hz
        self._n_ctrl = cfg.control_hz // cfg.policy_hz
        self._dt_ctrl = 1.0 / cfg.control_hz

        def oid(kind, name):
            return mujoco.mj_name2id(m, kind, name)

        site, body = mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_BODY
        self._tcp = oid(site, "tcp")
        self._ft_site = oid(site, "ft_site")
        self._src_site, self._tgt_site = oid(site, "source_socket"), oid(site, "target_socket")
        self._tip_site, self._grip_site = oid(site, "plug_tip"), oid(site, "plug_grip")
        self._strip = oid(body, "strip")
        self._plug = oid(body, "plug")
        self._gripper = oid(body, "gripper")
        self._key_light = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_LIGHT, "key")
        self._weld = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, "grasp")
        plug_jnt = oid(mujoco.mjtObj.mjOBJ_JOINT, "plug")
        self._plug_qadr = int(m.jnt_qposadr[plug_jnt])
        self._plug_dadr = int(m.jnt_dofadr[plug_jnt])
        fl, fr = (
            oid(mujoco.mjtObj.mjOBJ_JOINT, "finger_l"),
            oid(mujoco.mjtObj.mjOBJ_JOINT, "finger_r"),
        )
        self._finger_q = [int(m.jnt_qposadr[fl]), int(m.jnt_qposadr[fr])]
        adr = m.sensor_adr
        self._f_adr = int(adr[oid(mujoco.mjtObj.mjOBJ_SENSOR, "ft_force")])
        self._t_adr = int(adr[oid(mujoco.mjtObj.mjOBJ_SENSOR, "ft_torque")])
        # Arm/tool contacts with the table and the strip, counted by MuJoCo contact sensors.
        self._table_adr = int(adr[oid(mujoco.mjtObj.mjOBJ_SENSOR, "robot_table")])
        self._strip_adr = int(adr[oid(mujoco.mjtObj.mjOBJ_SENSOR, "robot_strip")])
        self._ws_lo = tuple(float(v) for v in cfg.workspace_low)
        self._ws_hi = tuple(float(v) for v in cfg.workspace_high)
        # Payload (gripper subtree) for wrench compensation.
        self._grip_mass = float(m.body_subtreemass[self._gripper])
        self._jac = np.zeros((6, m.nv))
        self._tau_lim = np.array(TORQUE_LIMITS)
        self._vel_lim = np.array(VEL_LIMITS)
        self._home_q = self._solve_home()
        self._renderer = None
        privileged = cfg.obs_mode == "state"
        self.state_names = state_names(privileged)
        self.action_names = spaces.ACTION_NAMES
        self.render_mode = render_mode
        self.action_space = action_space()
        self.observation_space = observation_space(
            len(self.state_names), cfg.image_size if cfg.obs_mode == "image" else None
        )
        self.metadata = {
            "render_modes": list(RENDER_MODES),
            "render_fps": cfg.policy_hz,
            "obs_mode": cfg.obs_mode,
            "privileged_state": privileged,
            "policy_hz": cfg.policy_hz,
            "control_hz": cfg.control_hz,
            "physics_hz": cfg.physics_hz,
            "image_size": cfg.image_size if cfg.obs_mode == "image" else None,
            "state_names": list(self.state_names),
            "action_names": list(self.action_names),
            "action_dim": spaces.ACTION_DIM,
            "condition": cfg.condition,
            "condition_magnitudes": condition_magnitudes(self.condition),
            "config": asdict(cfg),
        }
        self._episode_ready = False

    # ------------------------------------------------------------------ kinematics helpers
    def _solve_home(self) -> np.ndarray:
        m, d = self.model, mujoco.MjData(self.model)
        q = HOME_Q_GUESS.copy()
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        for _ in range(200):
            d.qpos[:6] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            p = d.site_xpos[self._tcp]
            r = d.site_xmat[self._tcp].reshape(3, 3)
            err = np.concatenate([HOME_TCP - p, spaces.rotvec_from_matrix(HOME_ROT @ r.T)])
            if np.abs(err).max() < 1e-9:
                break
            mujoco.mj_jacSite(m, d, jp, jr, self._tcp)
            j = np.vstack([jp[:, :6], jr[:, :6]])
            q = q + np.linalg.solve(j.T @ j + 1e-6 * np.eye(6), j.T @ err)
        return q

    def _tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        d = self.data
        return d.site_xpos[self._tcp].copy(), d.site_xmat[self._tcp].reshape(3, 3).copy()

    def _force(self) -> np.ndarray:
        """Force part of :meth:`_wrench` (cheap; checked every control step)."""
        d = self.data
        mass = self._grip_mass + (self.geometry.plug_mass if self._grasped else 0.0)
        g_sensor = d.site_xmat[self._ft_site].reshape(3, 3)[2] * (-9.81 * mass)
        return d.sensordata[self._f_adr : self._f_adr + 3] + g_sensor

    def _wrench(self) -> np.ndarray:
        """F/T reading in the sensor frame, minus the static load of the tool (and plug)."""
        d = self.data
        r = d.site_xmat[self._ft_site].reshape(3, 3)
        mass = self._grip_mass + (self.geometry.plug_mass if self._grasped else 0.0)
        g_sensor = r.T @ np.array([0.0, 0.0, -9.81 * mass])
        raw_f = d.sensordata[self._f_adr : self._f_adr + 3]
        raw_t = d.sensordata[self._t_adr : self._t_adr + 3]
        # Static: the sensor carries the weight; its moment about the site from the COM.
        com = d.subtree_com[self._gripper] - d.site_xpos[self._ft_site]
        t_static = spaces.cross3(r.T @ com, g_sensor)
        return np.concatenate([raw_f + g_sensor, raw_t + t_static])

    # ------------------------------------------------------------------ API
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode from ``seed`` (None: drawn from ``np_random``); ``options`` unused."""
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, EPISODE_SEED_MAX))
        m, d = self.model, self.data
        seed = int(seed)
        rng_pose = np.random.default_rng([seed, 0])
        rng_light = np.random.default_rng([seed, 1])
        sx, sy, syaw = self.condition.sample_strip(rng_pose)
        light = self.condition.sample_light(rng_light)
        mujoco.mj_resetData(m, d)
        m.body_pos[self._strip] = (sx, sy, 0.0)
        m.body_quat[self._strip] = _yaw_quat(syaw)
        kd = np.asarray(light["key_dir"], dtype=float)
        m.light_dir[self._key_light] = kd / np.linalg.norm(kd)
        m.light_pos[self._key_light] = np.array([sx, sy, 0.0]) - 1.5 * m.light_dir[self._key_light]
        m.light_diffuse[self._key_light] = light["key_diffuse"]
        d.qpos[:6] = self._home_q
        for a in self._finger_q:
            d.qpos[a] = FINGER_MAX_OPEN
        d.ctrl[6:8] = FINGER_MAX_OPEN
        d.eq_active[self._weld] = 0
        mujoco.mj_kinematics(m, d)
        src = d.site_xpos[self._src_site].copy()
        d.qpos[self._plug_qadr : self._plug_qadr + 3] = src
        d.qpos[self._plug_qadr + 3 : self._plug_qadr + 7] = _yaw_quat(syaw)
        mujoco.mj_forward(m, d)
        self._strip_pose = (sx, sy, syaw)
        self._source = (src, syaw)
        self._target = (d.site_xpos[self._tgt_site].copy(), syaw)
        self._target_p, self._target_r = self._tcp_pose()
        self._grasped = False
        self._unplugged = False
        self._phase = 0
        self._seated_time = 0.0
        self._ee_log = [self._target_p.copy()]
        self._ins_forces: list[float] = []
        self._steps = 0
        self._done = False
        self._outcome: TrialOutcome | None = None
        self._last_wrench = self._wrench()
        self._max_force = 0.0
        self._cond_params = {
            "condition": self.config.condition,
            **condition_magnitudes(self.condition),
            "strip_x": sx,
            "strip_y": sy,
            "strip_yaw": syaw,
            "key_light_dir": [float(x) for x in m.light_dir[self._key_light]],
            "key_light_diffuse": [float(x) for x in m.light_diffuse[self._key_light]],
            "seed": seed,
        }
        self._episode_ready = True
        return self._obs(), self._info(contact_force=0.0)

    def step(self, action: np.ndarray):
        if not self._episode_ready:
            raise MpregError("call reset(seed) before step()")
        if self._done:
            raise MpregError("episode is over; call reset(seed)")
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.shape[0] != spaces.ACTION_DIM:
            raise MpregError(f"action must have {spaces.ACTION_DIM} entries, got {a.shape[0]}")
        if not np.all(np.isfinite(a)):
            return self._finish(abort="invalid_action")
        cfg = self.config
        act = spaces.decode_action(a)
        grip, soft = act.gripper, act.soft
        kp, kr = (cfg.soft_kp, cfg.soft_kr) if soft else (cfg.stiff_kp, cfg.stiff_kr)
        dpos, drot = 2.0 * math.sqrt(kp * 3.0), 2.0 * math.sqrt(kr * 0.05)

        p_now, r_now = self._tcp_pose()
        p0, r0 = self._target_p, self._target_r
        p1, r1, rot_total = spaces.next_target(
            p0, r0, p_now, r_now, act, cfg.max_target_lead_m, cfg.max_target_lead_rad
        )
        v_ref = (p1 - p0) * cfg.policy_hz
        w_ref = rot_total * cfg.policy_hz
        d = self.data
        d.ctrl[6:8] = FINGER_MAX_OPEN * (1.0 - grip)
        closing = grip >= spaces.GRIPPER_CLOSE_THRESHOLD
        if not closing and self._grasped:
            self._set_grasp(False)
        n = self._n_ctrl
        # Interpolated targets for all control steps of this policy step (vectorised).
        fr = np.arange(1, n + 1) / n
        pts = p0 + np.outer(fr, p1 - p0)
        rts = _rotmat_batch(rot_total, fr) @ r0
        gain = np.array([kp, kp, kp, kr, kr, kr])
        damp = np.array([dpos, dpos, dpos, drot, drot, drot])
        vref = np.concatenate([v_ref, w_ref])
        abort = None
        contact_force = 0.0
        for k in range(n):
            contact_force, abort = self.control_tick(pts[k], rts[k], vref, gain, damp, closing)
            if abort or self._seated_time >= cfg.dwell_s:
                break
        wrench = self._wrench()
        self._last_wrench = wrench
        self._target_p, self._target_r = p1, r1
        self._steps += 1
        if abort:
            return self._finish(abort=abort, contact_force=contact_force)
        if self._seated_time >= cfg.dwell_s:
            self._phase = PHASES.index("done")
            return self._finish(contact_force=contact_force)
        if d.time >= cfg.task_budget_s - 1e-9:
            return self._finish(truncated=True, contact_force=contact_force)
        return self._obs(), 0.0, False, False, self._info(contact_force)

    def gains(self, soft: bool) -> tuple[np.ndarray, np.ndarray]:
        """(stiffness, damping) 6-vectors of the impedance controller for a compliance mode."""
        cfg = self.config
        kp, kr = (cfg.soft_kp, cfg.soft_kr) if soft else (cfg.stiff_kp, cfg.stiff_kr)
        dpos, drot = 2.0 * math.sqrt(kp * 3.0), 2.0 * math.sqrt(kr * 0.05)
        return np.array([kp, kp, kp, kr, kr, kr]), np.array([dpos, dpos, dpos, drot, drot, drot])

    def control_tick(
        self,
        p_target: np.ndarray,
        r_target: np.ndarray,
        vref: np.ndarray,
        gain: np.ndarray,
        damp: np.ndarray,
        closing: bool,
    ) -> tuple[float, str | None]:
        """One controller period toward one target: impedance torques, physics substeps, grasp,
        phase and abort bookkeeping. Returns (wrist force norm, abort reason or None).

        Shared by :meth:`step` and the AUBO simulator stand-in (``mpreg.runner.sim_aubo``), so
        both track a target with the same controller."""
        m, d, tcp, jac = self.model, self.data, self._tcp, self._jac
        mujoco.mj_jacSite(m, d, jac[:3], jac[3:], tcp)
        j6 = jac[:, :6]
        qd = d.qvel[:6]
        e = r_target @ d.site_xmat[tcp].reshape(3, 3).T
        err = np.empty(6)
        err[:3] = p_target - d.site_xpos[tcp]
        err[3] = 0.5 * (e[2, 1] - e[1, 2])
        err[4] = 0.5 * (e[0, 2] - e[2, 0])
        err[5] = 0.5 * (e[1, 0] - e[0, 1])
        tau = j6.T @ (gain * err - damp * (j6 @ qd - vref))
        over = np.abs(qd) - self._vel_lim * 0.9
        if over.max() > 0:
            tau -= 40.0 * np.sign(qd) * np.maximum(over, 0.0)
        d.ctrl[:6] = np.minimum(np.maximum(tau, -self._tau_lim), self._tau_lim)
        mujoco.mj_step(m, d, self._n_sub)
        self._ee_log.append(d.site_xpos[tcp].copy())
        if closing and not self._grasped and self._grasp_ok():
            self._set_grasp(True)
        force = self._force()
        contact_force = float(math.sqrt(force @ force))
        if contact_force > self._max_force:
            self._max_force = contact_force
        abort = self._check_abort(contact_force)
        self._update_phase(contact_force)
        return contact_force, abort

    def close(self) -> None:
        """Free the renderer (the MuJoCo model and data go with the object)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------ internals
    def _grasp_ok(self) -> bool:
        d, g = self.data, self.geometry
        r = d.site_xmat[self._tcp].reshape(3, 3)
        rel = r.T @ (d.site_xpos[self._grip_site] - d.site_xpos[self._tcp])
        opening = d.qpos[self._finger_q[0]] + d.qpos[self._finger_q[1]]
        # The fingers close along y: a parallel gripper on a compliant wrist centres itself on
        # a plug anywhere inside its open span, so the closing axis tolerates GRASP_TOL_Y.
        return (
            opening < 2 * g.plug_half_y + 0.002
            and abs(rel[1]) < GRASP_TOL_Y
            and abs(rel[2]) < GRASP_TOL_Z
            and abs(rel[0]) < max(g.plug_half_x - 0.004, 0.004)
        )

    def _set_grasp(self, on: bool) -> None:
        m, d = self.model, self.data
        if on:
            # Weld at the current relative pose (no jump): plug pose in the gripper frame.
            pg, qg = d.xpos[self._gripper], d.xquat[self._gripper]
            pp, qp = d.xpos[self._plug], d.xquat[self._plug]
            rg = d.xmat[self._gripper].reshape(3, 3)
            rel_p = rg.T @ (pp - pg)
            qg_inv = np.zeros(4)
            mujoco.mju_negQuat(qg_inv, qg)
            rel_q = np.zeros(4)
            mujoco.mju_mulQuat(rel_q, qg_inv, qp)
            m.eq_data[self._weld, 0:3] = 0.0
            m.eq_data[self._weld, 3:6] = rel_p
            m.eq_data[self._weld, 6:10] = rel_q
            m.eq_data[self._weld, 10] = 1.0
        d.eq_active[self._weld] = 1 if on else 0
        self._grasped = on

    def _check_abort(self, force: float) -> str | None:
        d, cfg = self.data, self.config
        if force > cfg.force_limit_n:
            return "force_limit"
        if np.abs(d.qpos[:6]).max() > JOINT_RANGE - 0.005:
            return "joint_limit"
        sd = d.sensordata
        if sd[self._table_adr] > 0:
            return "collision_table"
        if sd[self._strip_adr] > 0:
            return "collision_strip"
        x, lo, hi = d.site_xpos[self._tcp], self._ws_lo, self._ws_hi
        if not (lo[0] <= x[0] <= hi[0] and lo[1] <= x[1] <= hi[1] and lo[2] <= x[2] <= hi[2]):
            return "workspace"
        return None

    def _socket_relation(self, socket_pos: np.ndarray) -> tuple[float, float]:
        """(lateral distance, depth) of the plug tip with respect to a socket axis."""
        tip = self.data.site_xpos[self._tip_site]
        return float(np.hypot(*(tip[:2] - socket_pos[:2]))), float(socket_pos[2] - tip[2])

    def _update_phase(self, force: float) -> None:
        g, d = self.geometry, self.data
        idx = PHASES.index
        if self._grasped:
            self._phase = max(self._phase, idx("grasp"))
            _, src_depth = self._socket_relation(self._source[0])
            if src_depth < -0.002:
                self._unplugged = True
                self._phase = max(self._phase, idx("unplug"))
        lat, depth = self._socket_relation(self._target[0])
        if self._unplugged and lat < 0.01:
            self._phase = max(self._phase, idx("transfer"))
        if self._phase >= idx("transfer"):
            self._ins_forces.append(force)
            if depth > 0.003 and lat < g.bore_half + 0.001:
                self._phase = max(self._phase, idx("insert"))
        upright = d.xmat[self._plug][8] > math.cos(math.radians(10.0))
        seated = (
            self._unplugged
            and lat < g.bore_half + 0.001
            and depth >= g.pin_length - self.config.seat_tolerance_m
            and upright
        )
        self._seated_time = self._seated_time + self._dt_ctrl if seated else 0.0

    def _finish(
        self, abort: str | None = None, truncated: bool = False, contact_force: float = 0.0
    ):
        self._done = True
        success = abort is None and self._phase == PHASES.index("done")
        metrics = trial_metrics(
            np.asarray(self._ee_log), self._dt_ctrl, self._ins_forces or None, float(self.data.time)
        )
        self._outcome = TrialOutcome(
            success=bool(success),
            aborted=abort is not None,
            abort_reason=abort,
            phase_reached=PHASES[self._phase],
            metrics=metrics,
            condition_params=dict(self._cond_params),
        )
        info = self._info(contact_force)
        info["outcome"] = self._outcome
        reward = 1.0 if success else 0.0
        return self._obs(), reward, not truncated, truncated, info

    def privileged(self) -> dict[str, Any]:
        """Ground-truth poses (for the scripted demonstrator and diagnostics)."""
        d = self.data
        return {
            "source_pos": self._source[0].copy(),
            "source_yaw": self._source[1],
            "target_pos": self._target[0].copy(),
            "target_yaw": self._target[1],
            "plug_pos": d.xpos[self._plug].copy(),
            "plug_rot": d.xmat[self._plug].reshape(3, 3).copy(),
            "plug_tip": d.site_xpos[self._tip_site].copy(),
            "grasped": self._grasped,
            "geometry": dict(self._geometry_dict),
        }

    def _obs(self) -> dict[str, np.ndarray]:
        d = self.data
        p, r = self._tcp_pose()
        opening = float(d.qpos[self._finger_q[0]] + d.qpos[self._finger_q[1]])
        if self.config.obs_mode == "state":
            state = build_state(
                p,
                r,
                self._last_wrench,
                opening,
                self._source,
                self._target,
                (d.xpos[self._plug], d.xmat[self._plug].reshape(3, 3)),
            )
            return {"state": state}
        return {"state": build_state(p, r, self._last_wrench, opening), "image": self.render()}

    def render(self, camera: str | None = None) -> np.ndarray:
        """RGB image (uint8, H x W x 3) from the eye-in-hand camera (or another camera)."""
        if self._renderer is None:
            size = self.config.image_size
            self._renderer = mujoco.Renderer(self.model, size, size)
        self._renderer.update_scene(self.data, camera=camera or self.config.camera)
        return self._renderer.render().copy()

    def _info(self, contact_force: float) -> dict[str, Any]:
        d = self.data
        lat, depth = self._socket_relation(self._target[0])
        return {
            "phase": PHASES[self._phase],
            "time_s": float(d.time),
            "grasped": self._grasped,
            "contact": {
                "n_contacts": int(d.ncon),
                "wrist_force_n": contact_force,
                "max_wrist_force_n": self._max_force,
                "target_lateral_m": lat,
                "target_depth_m": depth,
            },
            "privileged": self.privileged(),
        }

    @property
    def outcome(self) -> TrialOutcome | None:
        return self._outcome

    @property
    def condition_params(self) -> dict[str, Any]:
        """Condition magnitudes and the values drawn for the current episode."""
        return dict(self._cond_params)
