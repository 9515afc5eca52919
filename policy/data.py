"""Demonstrations -> training windows, the state/action layouts and min–max normalisation.

Window convention (fixed here): a sample at time t holds the observations at t−1 and t
(``obs_horizon`` = 2; clamped to the first step at an episode's start) and the actions
a_t … a_{t+H−1} (``pred_horizon`` = H), so the first predicted action is the one executed
now and p_0 is the end-effector position observed at t. Past an episode's end the chunk is
padded with a *hold* action: the last action with its translation increment set to zero.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from mpreg.ledger.errors import MpregError

# The 11-D action layout is the sim's, defined once in sim/spaces.py (translation increment
# (3), 6-D rotation increment (6), gripper, compliance); policy code reads it from there.
from mpreg.sim.spaces import ACTION_DIM
from mpreg.sim.spaces import TRANSLATION as A_TRANS

# State layout contract: ee position (3), ee 6-D rotation (6), wrench (6), gripper (1), then
# (state observation mode only) privileged entries.
N_PROPRIO = 16
STATE_MIN_HALF_RANGE = 1e-2
ACTION_MIN_HALF_RANGE = 1e-3


class DemoSet(Protocol):
    episodes: list[dict[str, Any]]
    meta: dict[str, Any]
    sha256: str


def load_demo_set(demos_dir: str | Path) -> DemoSet:
    """Load demonstrations with `mpreg.sim.demos.load_demos`, with clear errors."""
    p = Path(demos_dir)
    if not p.exists():
        raise MpregError(f"demonstrations directory not found: {p}")
    if not p.is_dir():
        raise MpregError(f"demonstrations path is not a directory: {p}")
    try:
        from mpreg.sim.demos import load_demos
    except ImportError as exc:  # pragma: no cover - depends on the sim room
        raise MpregError(
            f"cannot load demonstrations (mpreg.sim.demos unavailable: {exc})"
        ) from None
    ds = load_demos(p)
    check_demo_set(ds)
    return ds


def check_demo_set(ds: DemoSet) -> None:
    if not getattr(ds, "episodes", None):
        raise MpregError("the demonstration set has no episodes")
    for i, ep in enumerate(ds.episodes):
        s, a = np.asarray(ep["state"]), np.asarray(ep["action"])
        if s.ndim != 2 or a.ndim != 2 or len(s) != len(a) or len(s) < 1:
            raise MpregError(f"episode {i}: state/action must be (T,S)/(T,{ACTION_DIM}) arrays")
        if a.shape[1] != ACTION_DIM:
            raise MpregError(f"episode {i}: actions have {a.shape[1]} dims, expected {ACTION_DIM}")


# ----------------------------------------------------------------------------- layout


_TRIPLE = re.compile(r"^(.*?)([xyz])$")
_ROT_SUFFIXES = ("r11", "r21", "r31", "r12", "r22", "r32")  # columns, as mpreg.sim.spaces
_WRENCH_WORDS = ("wrench", "force", "torque", "ft_")


@dataclass
class StateLayout:
    """Where things are in the state vector, found by name (with the documented fallback).

    ``groups`` lists (kind, indices) for the SE(3) consistency transform: ``point`` (x, y, z
    positions, transformed as points), ``vector`` (rotated only: wrench if expressed in the
    base frame), ``rot6d`` (6-D rotation, left-multiplied) and ``yaw`` (cos, sin of a
    yaw-only orientation). Entries in no group are treated as invariant.
    """

    names: list[str]
    ee_pos: list[int]
    groups: list[tuple[str, list[int]]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "names": self.names,
            "ee_pos": self.ee_pos,
            "groups": [[k, list(ix)] for k, ix in self.groups],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StateLayout:
        return cls(list(d["names"]), list(d["ee_pos"]), [(k, list(ix)) for k, ix in d["groups"]])

    def select(self, indices: list[int]) -> StateLayout:
        """The layout of the sub-vector state[indices] (groups partly outside are dropped)."""
        pos = {j: i for i, j in enumerate(indices)}
        groups = [(k, [pos[j] for j in ix]) for k, ix in self.groups if all(j in pos for j in ix)]
        if not all(j in pos for j in self.ee_pos):
            raise MpregError("selected state entries do not include the end-effector position")
        return StateLayout([self.names[j] for j in indices], [pos[j] for j in self.ee_pos], groups)


def state_layout(
    names: list[str] | None, state_dim: int, wrench_frame: str = "tool"
) -> StateLayout:
    """Build the layout from ``meta["state_names"]``; fall back to the positional contract.

    The end-effector position is the x/y/z triple named ``ee_`` (``ee_x``, as in
    `mpreg.sim.observation`) or ``ee_pos_``/``eef_pos_``/``tcp_pos_``; without such names the
    positional contract (entries 0–2 position, 3–8 rotation, 9–14 wrench) is used.
    """
    if not names or len(names) != state_dim:
        names = [f"s{i}" for i in range(state_dim)]
    low = [str(n).lower() for n in names]
    index = {n: i for i, n in enumerate(low)}

    triples: dict[str, dict[str, int]] = {}
    for i, n in enumerate(low):
        m = _TRIPLE.match(n)
        if m:
            triples.setdefault(m.group(1), {})[m.group(2)] = i
    triples = {p: t for p, t in triples.items() if len(t) == 3}

    ee_pos: list[int] | None = None
    for cand in ("ee_pos_", "ee_", "eef_pos_", "tcp_pos_", "ee_pos"):
        if cand in triples:
            t = triples[cand]
            ee_pos = [t["x"], t["y"], t["z"]]
            break
    if ee_pos is None:  # positional contract
        groups: list[tuple[str, list[int]]] = []
        if state_dim >= 15:
            groups = [("point", [0, 1, 2]), ("rot6d", list(range(3, 9)))]
            if wrench_frame == "base":
                groups += [("vector", [9, 10, 11]), ("vector", [12, 13, 14])]
        return StateLayout(list(names), [0, 1, 2], groups)

    groups = []
    for prefix, t in triples.items():
        ix = [t["x"], t["y"], t["z"]]
        if any(w in prefix for w in _WRENCH_WORDS):
            if wrench_frame == "base":
                groups.append(("vector", ix))
        elif "vel" in prefix:
            groups.append(("vector", ix))
        else:
            groups.append(("point", ix))
    prefixes = {n[: -len(s)] for n in low for s in _ROT_SUFFIXES if n.endswith(s)}
    for prefix in sorted(prefixes):
        ix = [index.get(prefix + s) for s in _ROT_SUFFIXES]
        if all(i is not None for i in ix):
            groups.append(("rot6d", ix))
    for n in low:
        if n.endswith("cos_yaw"):
            prefix = n[: -len("cos_yaw")]
            if prefix + "sin_yaw" in index:
                groups.append(("yaw", [index[n], index[prefix + "sin_yaw"]]))
    return StateLayout(list(names), ee_pos, groups)


# ----------------------------------------------------------------------------- normaliser


@dataclass
class MinMax:
    """x_n = (x − centre) / half_range: min–max normalisation of each dimension to [−1, 1].

    ``half_range`` is floored at ``min_half_range`` (state 1e-2, actions 1e-3 in raw units:
    see `STATE_MIN_HALF_RANGE`): a nearly constant dimension (a rotation entry that is 1 up
    to 1e-3, a socket height that never changes) then maps to ≈ 0 instead of amplifying
    tiny deviations into large inputs, and a constant *action* dimension cannot be produced
    with a large error (the sampler clips to [−1, 1], i.e. ±floor in raw units).
    """

    centre: np.ndarray
    half_range: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray, min_half_range: float = 1e-6) -> MinMax:
        lo, hi = x.min(axis=0).astype(np.float64), x.max(axis=0).astype(np.float64)
        half = np.maximum((hi - lo) / 2, min_half_range)
        return cls((hi + lo) / 2, half)

    def to_dict(self) -> dict[str, list[float]]:
        return {"centre": self.centre.tolist(), "half_range": self.half_range.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, list[float]]) -> MinMax:
        return cls(np.asarray(d["centre"], np.float64), np.asarray(d["half_range"], np.float64))


# ----------------------------------------------------------------------------- windows


def state_indices(layout: StateLayout, obs_mode: str) -> list[int]:
    """State entries the policy sees: all in state mode, proprioception only with images."""
    n = len(layout.names)
    if obs_mode == "state":
        return list(range(n))
    return list(range(min(N_PROPRIO, n)))


@dataclass
class Windows:
    """All training windows of a demonstration set, as arrays (raw units)."""

    obs: np.ndarray  # (N, To, S_sel) float32
    action: np.ndarray  # (N, H, 11) float32
    p0: np.ndarray  # (N, 3) current ee position
    frame_index: np.ndarray  # (N, To, 2) (episode, step) of each observation frame


def build_windows(
    ds: DemoSet, sel: list[int], ee_pos: list[int], obs_horizon: int, pred_horizon: int
) -> Windows:
    obs, act, p0, fidx = [], [], [], []
    for e, ep in enumerate(ds.episodes):
        s = np.asarray(ep["state"], np.float32)
        a = np.asarray(ep["action"], np.float32)
        T = len(s)
        hold = a[-1].copy()
        hold[A_TRANS] = 0.0
        pad = np.concatenate([a, np.repeat(hold[None], pred_horizon, axis=0)], axis=0)
        for t in range(T):
            oi = [max(t - obs_horizon + 1 + j, 0) for j in range(obs_horizon)]
            obs.append(s[oi][:, sel])
            act.append(pad[t : t + pred_horizon])
            p0.append(s[t, ee_pos])
            fidx.append([[e, i] for i in oi])
    return Windows(
        np.stack(obs), np.stack(act), np.stack(p0).astype(np.float32), np.asarray(fidx, np.int64)
    )
