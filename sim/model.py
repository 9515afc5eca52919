"""MJCF of the AUBO-i5 cell, generated from Python (no copied models).

The arm follows the AUBO-i5 UR-style DH table (standard DH, ``T_i = Rz(q_i) Tz(d_i) Tx(a_i)
Rx(alpha_i)``) with the joints placed where the official URDF places them: shoulder (0, 0,
0.122), upper arm (0, 0.1215, 0), forearm (0.408, 0, 0), wrist 1 (0.376, 0, 0), wrist 2
(0, 0.1025, 0), wrist 3 (0, -0.094, 0), each revolute about its local z. The body rotations
(alpha) are chosen so that the chain equals the DH chain exactly; q = 0 is the arm stretched
horizontally along +x (see :func:`dh_fk`).

The flange carries a force/torque site, a two-finger parallel gripper and an eye-in-hand
camera. The cell is a table, a power strip with a source and a target socket (square bores)
and a plug (a box body with a round, flat-ended pin); the bores have a 45-degree chamfer.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402

# AUBO-i5 DH (standard convention), metres / radians.
DH_D = (0.122, 0.1215, 0.0, 0.0, 0.1025, 0.094)
DH_A = (0.0, 0.408, 0.376, 0.0, 0.0, 0.0)
DH_ALPHA = (-math.pi / 2, 0.0, 0.0, -math.pi / 2, math.pi / 2, 0.0)
JOINT_RANGE = 3.054
VEL_LIMITS = (2.596, 2.596, 2.596, 3.1105, 3.1105, 3.1105)
TORQUE_LIMITS = (150.0, 150.0, 150.0, 40.0, 40.0, 40.0)
LINK_MASSES = (1.54, 4.85, 10.84, 2.85, 1.63, 1.63, 0.20)  # base, shoulder .. wrist 3
JOINT_NAMES = ("shoulder", "upper_arm", "forearm", "wrist1", "wrist2", "wrist3")

# Tool: distance from the flange to the tool centre point (between the finger pads).
TCP_OFFSET = 0.135
FINGER_PAD_HALF = (0.004, 0.003, 0.010)  # x, y (closing axis), z
FINGER_MAX_OPEN = 0.030  # per finger travel (m): opening 0..0.06
TABLE_TOP = 0.0

# Contact categories (contype bits).
CAT_STATIC, CAT_PLUG, CAT_ARM, CAT_TOOL = 1, 2, 4, 8


@dataclass(frozen=True)
class CellGeometry:
    """Plug/socket/strip geometry (metres). Defaults are the demonstration ("seen") variant."""

    pin_radius: float = 0.0075
    clearance: float = 0.0010  # diametral: bore side = 2 * pin_radius + clearance
    pin_length: float = 0.020  # below the plug body, tip included
    plug_half_x: float = 0.015
    plug_half_y: float = 0.012  # gripped across this axis
    plug_height: float = 0.030
    plug_mass: float = 0.05
    strip_half_x: float = 0.040
    strip_half_y: float = 0.150
    strip_height: float = 0.040
    bore_depth: float = 0.025
    socket_offset: float = 0.070  # sockets at local y = -offset (source) and +offset (target)
    chamfer: float = 0.002  # 45-degree chamfer width at the bore entry

    @property
    def bore_half(self) -> float:
        return self.pin_radius + self.clearance / 2.0


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.atleast_1d(v))


def _rx_quat(alpha: float) -> np.ndarray:
    return np.array([math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0])


def dh_fk(q: np.ndarray) -> np.ndarray:
    """Flange pose (4x4) of the DH chain in the base frame (base at the world origin)."""
    t = np.eye(4)
    for i in range(6):
        ct, st = math.cos(q[i]), math.sin(q[i])
        ca, sa = math.cos(DH_ALPHA[i]), math.sin(DH_ALPHA[i])
        a, d = DH_A[i], DH_D[i]
        ti = np.array(
            [
                [ct, -st * ca, st * sa, a * ct],
                [st, ct * ca, -ct * sa, a * st],
                [0.0, sa, ca, d],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        t = t @ ti
    return t


def _link_geom(name: str, p0, p1, radius: float, rgba: str) -> str:
    return (
        f'<geom name="{name}" type="capsule" fromto="{_fmt(p0)} {_fmt(p1)}" size="{radius}" '
        f'contype="{CAT_ARM}" conaffinity="{CAT_STATIC}" rgba="{rgba}" mass="0"/>'
    )


def _inertial(mass: float, pos, half_len: float, radius: float) -> str:
    ixx = mass * (3 * radius**2 + (2 * half_len) ** 2) / 12.0
    izz = mass * radius**2 / 2.0
    i = max(ixx, izz, 1e-4)
    return f'<inertial pos="{_fmt(pos)}" mass="{mass}" diaginertia="{i:.5g} {i:.5g} {i:.5g}"/>'


def _joint(name: str, idx: int) -> str:
    armature = 0.25 if idx < 3 else 0.08
    damping = 4.0 if idx < 3 else 1.0
    return (
        f'<joint name="{name}" axis="0 0 1" range="{-JOINT_RANGE} {JOINT_RANGE}" '
        f'armature="{armature}" damping="{damping}"/>'
    )


def _strip_geoms(g: CellGeometry) -> list[str]:
    """Strip as boxes: a base slab below the bores and a top layer leaving two square bores."""
    hx, hy, h, b = g.strip_half_x, g.strip_half_y, g.strip_height, g.bore_half
    z_floor = h - g.bore_depth
    out = []
    att = f'contype="{CAT_STATIC}" conaffinity="0" rgba="0.92 0.92 0.9 1"'
    out.append(
        f'<geom name="strip_base" type="box" size="{hx} {hy} {z_floor / 2}" '
        f'pos="0 0 {z_floor / 2}" {att}/>'
    )
    c = g.chamfer
    ys_of = (-g.socket_offset, g.socket_offset)
    # Two layers: the lower one leaves bores of half-width b, the upper (chamfer-thick) one
    # leaves b + c; rotated boxes fill in the 45-degree chamfer faces.
    for tag, z0, z1, hb in (("lo", z_floor, h - c, b), ("hi", h - c, h, b + c)):
        zc, hz = (z0 + z1) / 2, (z1 - z0) / 2
        side = (hx - hb) / 2
        for sgn, nm in ((-1, "neg"), (1, "pos")):
            out.append(
                f'<geom name="strip_{tag}_side_{nm}" type="box" size="{side} {hy} {hz}" '
                f'pos="{sgn * (hb + side)} 0 {zc}" {att}/>'
            )
        ys = [-hy, ys_of[0] - hb, ys_of[0] + hb, ys_of[1] - hb, ys_of[1] + hb, hy]
        for k in range(3):
            y0, y1 = ys[2 * k], ys[2 * k + 1]
            out.append(
                f'<geom name="strip_{tag}_mid{k}" type="box" size="{hb} {(y1 - y0) / 2} {hz}" '
                f'pos="0 {(y0 + y1) / 2} {zc}" {att}/>'
            )
    q = c / math.sqrt(2.0)
    s45 = math.sin(math.pi / 8)
    c45 = math.cos(math.pi / 8)
    for j, yc in enumerate(ys_of):
        for sgn in (-1, 1):
            out.append(  # walls facing +-x: rotate 45 deg about y
                f'<geom name="chamfer{j}_x{sgn:+d}" type="box" size="{q} {b + c} {q}" '
                f'pos="{sgn * (b + c)} {yc} {h - c}" quat="{c45} 0 {s45} 0" {att} '
                f'friction="0.4 0.005 0.0001"/>'
            )
            out.append(  # walls facing +-y: rotate 45 deg about x
                f'<geom name="chamfer{j}_y{sgn:+d}" type="box" size="{b + c} {q} {q}" '
                f'pos="0 {yc + sgn * (b + c)} {h - c}" quat="{c45} {s45} 0 0" {att} '
                f'friction="0.4 0.005 0.0001"/>'
            )
    for name, y, rgba in (
        ("source", -g.socket_offset, "0.2 0.5 0.9 1"),
        ("target", g.socket_offset, "0.9 0.4 0.2 1"),
    ):
        out.append(
            f'<geom name="{name}_mark" type="box" size="{b + 0.004} {b + 0.004} 0.0004" '
            f'pos="0 {y} {h + 0.0004}" contype="0" conaffinity="0" rgba="{rgba}"/>'
        )
        out.append(f'<site name="{name}_socket" pos="0 {y} {h}" size="0.003"/>')
    return out


def build_mjcf(geometry: CellGeometry | None = None, physics_hz: int = 500) -> str:
    """The whole cell as an MJCF string."""
    g = geometry or CellGeometry()
    ts = 1.0 / physics_hz
    grey, blue, dark = "0.75 0.77 0.8 1", "0.3 0.45 0.7 1", "0.2 0.2 0.22 1"
    r = 0.045
    # Link geoms: (body, geoms) in local frames.
    shoulder = [_link_geom("shoulder_g", (0, 0, -0.07), (0, 0, 0.03), r, blue)]
    upper = [
        _link_geom("upper_g0", (0, 0, -0.03), (0, 0, 0.03), r, grey),
        _link_geom("upper_g1", (0.06, 0, 0.0), (0.35, 0, 0.0), 0.04, grey),
    ]
    fore = [
        _link_geom("fore_g0", (0, 0, -0.11), (0, 0, -0.05), 0.038, blue),
        _link_geom("fore_g1", (0.05, 0, -0.1), (0.33, 0, -0.1), 0.032, grey),
    ]
    w1 = [_link_geom("wrist1_g", (0, 0, -0.11), (0, 0, 0.02), 0.032, blue)]
    w2 = [_link_geom("wrist2_g", (0, 0, -0.03), (0, 0, 0.03), 0.032, grey)]
    w3 = [_link_geom("wrist3_g", (0, 0, -0.045), (0, 0, -0.005), 0.032, blue)]

    pad_x, pad_y, pad_z = FINGER_PAD_HALF
    tool = f'contype="{CAT_TOOL}" conaffinity="{CAT_STATIC}"'
    finger_friction = 'friction="1.2 0.01 0.001"'
    # Camera on the gripper housing looking at the finger tips and beyond.
    cam_pos = np.array([-0.075, 0.0, 0.045])
    look = np.array([0.0, 0.0, TCP_OFFSET + 0.05])
    fwd = look - cam_pos
    fwd /= np.linalg.norm(fwd)
    cam_z = -fwd  # a MuJoCo camera looks along its -z
    up_hint = np.array([1.0, 0.0, 0.0])
    cam_y = up_hint - up_hint.dot(cam_z) * cam_z
    cam_y /= np.linalg.norm(cam_y)
    cam_x = np.cross(cam_y, cam_z)

    def chain(
        body: str, pos, alpha: float, joint_idx: int, geoms: list[str], mass: float, com, inner: str
    ) -> str:
        return (
            f'<body name="{body}" pos="{_fmt(pos)}" quat="{_fmt(_rx_quat(alpha))}" gravcomp="1">'
            f"{_inertial(mass, com, 0.05, 0.04)}{_joint(JOINT_NAMES[joint_idx], joint_idx)}"
            + "".join(geoms)
            + inner
            + "</body>"
        )

    gripper = (
        f'<body name="gripper" pos="0 0 0" gravcomp="1">'
        f'<inertial pos="0 0 0.05" mass="0.45" diaginertia="0.001 0.001 0.0006"/>'
        f'<site name="ft_site" pos="0 0 0" size="0.005"/>'
        f'<site name="tcp" pos="0 0 {TCP_OFFSET}" size="0.004" rgba="1 0 0 1"/>'
        f'<geom name="palm" type="box" size="0.022 0.045 0.03" pos="0 0 0.045" '
        f'{tool} rgba="{dark}" mass="0"/>'
        f'<camera name="wrist_cam" pos="{_fmt(cam_pos)}" xyaxes="{_fmt(cam_x)} {_fmt(cam_y)}" '
        f'fovy="70"/>'
        f'<geom name="cam_housing" type="box" size="0.012 0.015 0.012" pos="{_fmt(cam_pos)}" '
        f'contype="0" conaffinity="0" rgba="{dark}" mass="0"/>'
    )
    finger_z = TCP_OFFSET
    for side, sgn in (("l", 1.0), ("r", -1.0)):
        # Finger body: a slide along y; the pad's inner face is at y = sgn * opening / 2.
        gripper += (
            f'<body name="finger_{side}" pos="0 0 0" gravcomp="1">'
            f'<inertial pos="0 {sgn * 0.02} {finger_z - 0.03}" mass="0.05" '
            f'diaginertia="2e-5 2e-5 2e-5"/>'
            f'<joint name="finger_{side}" type="slide" axis="0 {sgn} 0" '
            f'range="0 {FINGER_MAX_OPEN}" damping="2" armature="0.01"/>'
            f'<geom name="finger_{side}_link" type="box" size="{pad_x} {pad_y} 0.03" '
            f'pos="0 {sgn * (pad_y + 0.0)} {finger_z - pad_z - 0.03}" {tool} rgba="{grey}" '
            f'mass="0"/>'
            f'<geom name="finger_{side}_pad" type="box" size="{pad_x * 2} {pad_y} {pad_z}" '
            f'pos="0 {sgn * pad_y} {finger_z}" {tool} {finger_friction} rgba="{dark}" mass="0"/>'
            f"</body>"
        )
    gripper += "</body>"

    arm = chain(
        "shoulder",
        (0, 0, DH_D[0]),
        0.0,
        0,
        shoulder,
        LINK_MASSES[1],
        (0, 0, 0),
        chain(
            "upper_arm",
            (0, DH_D[1], 0),
            DH_ALPHA[0],
            1,
            upper,
            LINK_MASSES[2],
            (0.2, 0, 0),
            chain(
                "forearm",
                (DH_A[1], 0, 0),
                DH_ALPHA[1],
                2,
                fore,
                LINK_MASSES[3],
                (0.18, 0, -0.1),
                chain(
                    "wrist1",
                    (DH_A[2], 0, 0),
                    DH_ALPHA[2],
                    3,
                    w1,
                    LINK_MASSES[4],
                    (0, 0, -0.05),
                    chain(
                        "wrist2",
                        (0, DH_D[4], 0),
                        DH_ALPHA[3],
                        4,
                        w2,
                        LINK_MASSES[5],
                        (0, 0, 0),
                        chain(
                            "wrist3",
                            (0, -DH_D[5], 0),
                            DH_ALPHA[4],
                            5,
                            w3,
                            LINK_MASSES[6],
                            (0, 0, -0.02),
                            '<site name="flange" pos="0 0 0" size="0.004"/>' + gripper,
                        ),
                    ),
                ),
            ),
        ),
    )

    ph = g.plug_height
    plug = (
        f'<body name="plug" pos="0 0 0.3"><freejoint name="plug"/>'
        f'<inertial pos="0 0 {ph * 0.45}" mass="{g.plug_mass}" '
        f'diaginertia="1.2e-5 1.2e-5 1e-5"/>'
        f'<geom name="plug_body" type="box" size="{g.plug_half_x} {g.plug_half_y} {ph / 2}" '
        f'pos="0 0 {ph / 2}" contype="{CAT_PLUG}" conaffinity="{CAT_STATIC | CAT_TOOL}" '
        f'friction="1.0 0.01 0.001" rgba="0.15 0.15 0.15 1" mass="0"/>'
        f'<geom name="plug_pin" type="cylinder" fromto="0 0 {-g.pin_length} 0 0 0" '
        f'size="{g.pin_radius}" contype="{CAT_PLUG}" conaffinity="{CAT_STATIC}" '
        f'friction="0.3 0.005 0.0001" rgba="0.8 0.7 0.3 1" mass="0"/>'
        f'<site name="plug_tip" pos="0 0 {-g.pin_length}" size="0.002"/>'
        f'<site name="plug_grip" pos="0 0 {ph / 2}" size="0.002"/>'
        "</body>"
    )

    strip = "".join(_strip_geoms(g))
    return f"""<mujoco model="aubo_i5_insertion_cell">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{ts:.6g}" integrator="implicitfast" cone="elliptic" impratio="3"
          gravity="0 0 -9.81"><flag multiccd="enable"/></option>
  <visual><global offwidth="640" offheight="480"/><quality shadowsize="1024"/></visual>
  <default><geom solref="0.004 1" solimp="0.95 0.99 0.001"/></default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.45 0.35 0.25" rgb2="0.5 0.4 0.3"
             width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light name="key" pos="0.5 -0.5 1.5" dir="0 0.3 -1" diffuse="0.8 0.8 0.8"
           specular="0.2 0.2 0.2" castshadow="false"/>
    <light name="fill" pos="-0.3 0.6 1.2" dir="0.3 -0.3 -1" diffuse="0.3 0.3 0.3"
           specular="0 0 0" castshadow="false"/>
    <geom name="table" type="box" size="0.8 0.8 0.02" pos="0.3 0 -0.02" material="table"
          contype="{CAT_STATIC}" conaffinity="0"/>
    <body name="base" pos="0 0 0">
      <inertial pos="0 0 0.04" mass="{LINK_MASSES[0]}" diaginertia="0.003 0.003 0.003"/>
      <geom name="base_g" type="cylinder" size="0.065 0.04" pos="0 0 0.04" contype="0"
            conaffinity="0" rgba="{dark}"/>
      {arm}
    </body>
    <body name="strip" pos="0.5 0 0">{strip}</body>
    {plug}
    <camera name="overview" pos="1.3 -0.9 0.9" xyaxes="0.6 0.8 0 -0.35 0.26 0.9"/>
  </worldbody>
  <actuator>
    {
        "".join(
            f'<motor name="{n}_motor" joint="{n}" ctrlrange="{-tl} {tl}"/>'
            for n, tl in zip(JOINT_NAMES, TORQUE_LIMITS, strict=True)
        )
    }
    <position name="finger_l_act" joint="finger_l" kp="300" kv="10" ctrlrange="0 {FINGER_MAX_OPEN}"
              forcerange="-25 25"/>
    <position name="finger_r_act" joint="finger_r" kp="300" kv="10" ctrlrange="0 {FINGER_MAX_OPEN}"
              forcerange="-25 25"/>
  </actuator>
  <equality>
    <weld name="grasp" body1="gripper" body2="plug" active="false" solref="0.004 1"/>
  </equality>
  <contact>
    <exclude body1="wrist3" body2="gripper"/>
  </contact>
  <sensor>
    <force name="ft_force" site="ft_site"/>
    <torque name="ft_torque" site="ft_site"/>
    <contact name="robot_table" subtree1="shoulder" geom2="table" data="found"/>
    <contact name="robot_strip" subtree1="shoulder" body2="strip" data="found"/>
  </sensor>
</mujoco>
"""


def build_model(geometry: CellGeometry | None = None, physics_hz: int = 500) -> mujoco.MjModel:
    """Compile the cell."""
    return mujoco.MjModel.from_xml_string(build_mjcf(geometry, physics_hz))
