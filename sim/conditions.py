"""The four condition classes, each with named, documented magnitudes.

Every episode draws the strip pose from its own random stream (``[seed, 0]``) and the light
from another (``[seed, 1]``), so ``seen`` and ``lighting`` with the same seed have the same
physics. The magnitudes and the values drawn are recorded in ``TrialOutcome.condition_params``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpreg.ledger.errors import MpregError
from mpreg.ledger.vocabulary import CONDITIONS
from mpreg.sim.model import CellGeometry

NOMINAL_STRIP_X = 0.50  # m, strip centre in the base frame
NOMINAL_STRIP_Y = 0.0
NOMINAL_KEY_DIR = (0.0, 0.3, -1.0)
NOMINAL_KEY_DIFFUSE = (0.8, 0.8, 0.8)


@dataclass(frozen=True)
class SeenCondition:
    """Demonstration distribution: small uniform jitter of the strip pose."""

    name: str = "seen"
    pos_jitter_m: float = 0.010  # uniform +- on x and y
    yaw_jitter_rad: float = math.radians(5.0)  # uniform +-

    def geometry(self) -> CellGeometry:
        return CellGeometry()

    def sample_strip(self, rng: np.random.Generator) -> tuple[float, float, float]:
        dx, dy = rng.uniform(-self.pos_jitter_m, self.pos_jitter_m, 2)
        yaw = rng.uniform(-self.yaw_jitter_rad, self.yaw_jitter_rad)
        return NOMINAL_STRIP_X + dx, NOMINAL_STRIP_Y + dy, yaw

    def sample_light(self, rng: np.random.Generator) -> dict[str, Any]:
        return {"key_dir": list(NOMINAL_KEY_DIR), "key_diffuse": list(NOMINAL_KEY_DIFFUSE)}


@dataclass(frozen=True)
class GeometryCondition(SeenCondition):
    """A plug/socket variant absent from the demos: tighter fit, longer pin, taller/wider body.

    Strip pose is drawn as in ``seen``.
    """

    name: str = "geometry"
    clearance_m: float = 0.0005  # diametral (seen: 0.0010)
    pin_length_m: float = 0.025  # seen: 0.020
    plug_height_m: float = 0.040  # seen: 0.030
    plug_half_x_m: float = 0.018  # seen: 0.015
    bore_depth_m: float = 0.030  # seen: 0.025

    def geometry(self) -> CellGeometry:
        return CellGeometry(
            clearance=self.clearance_m,
            pin_length=self.pin_length_m,
            plug_height=self.plug_height_m,
            plug_half_x=self.plug_half_x_m,
            bore_depth=self.bore_depth_m,
        )


@dataclass(frozen=True)
class PoseCondition(SeenCondition):
    """Strip displaced beyond the demos' range: |offset| in [min, max] per axis, random sign."""

    name: str = "pose"
    offset_min_m: float = 0.025
    offset_max_m: float = 0.050
    yaw_min_rad: float = math.radians(8.0)
    yaw_max_rad: float = math.radians(15.0)

    def sample_strip(self, rng: np.random.Generator) -> tuple[float, float, float]:
        mags = rng.uniform(self.offset_min_m, self.offset_max_m, 2)
        signs = rng.choice([-1.0, 1.0], 3)
        yaw = signs[2] * rng.uniform(self.yaw_min_rad, self.yaw_max_rad)
        return NOMINAL_STRIP_X + signs[0] * mags[0], NOMINAL_STRIP_Y + signs[1] * mags[1], yaw


@dataclass(frozen=True)
class LightingCondition(SeenCondition):
    """Key light tilted, dimmed or brightened and tinted; strip pose and physics as ``seen``."""

    name: str = "lighting"
    tilt_min_rad: float = math.radians(35.0)  # key light tilt from vertical (seen: ~17 deg)
    tilt_max_rad: float = math.radians(55.0)
    intensity_low: tuple[float, float] = (0.35, 0.55)  # scale ranges (seen: 1.0)
    intensity_high: tuple[float, float] = (1.5, 1.9)
    tints: tuple[tuple[float, float, float], ...] = field(
        default=((1.0, 0.78, 0.55), (0.6, 0.78, 1.0), (0.85, 1.0, 0.7))
    )

    def sample_light(self, rng: np.random.Generator) -> dict[str, Any]:
        az = rng.uniform(-math.pi, math.pi)
        tilt = rng.uniform(self.tilt_min_rad, self.tilt_max_rad)
        direction = [math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), -math.cos(tilt)]
        band = self.intensity_low if rng.random() < 0.5 else self.intensity_high
        scale = rng.uniform(*band)
        tint = self.tints[int(rng.integers(len(self.tints)))]
        diffuse = [min(1.0, NOMINAL_KEY_DIFFUSE[i] * scale * tint[i]) for i in range(3)]
        return {"key_dir": direction, "key_diffuse": diffuse, "intensity_scale": scale}


CONDITION_CLASSES = {
    "seen": SeenCondition,
    "geometry": GeometryCondition,
    "pose": PoseCondition,
    "lighting": LightingCondition,
}
assert tuple(CONDITION_CLASSES) == CONDITIONS


def make_condition(name: str, overrides: dict[str, Any] | None = None) -> SeenCondition:
    """The condition object for a name, with magnitude overrides (field name -> value)."""
    if name not in CONDITION_CLASSES:
        raise MpregError(f"unknown condition {name!r} (expected one of {', '.join(CONDITIONS)})")
    cond = CONDITION_CLASSES[name]()
    if overrides:
        known = {f.name for f in dataclasses.fields(cond)} - {"name"}
        bad = sorted(set(overrides) - known)
        if bad:
            raise MpregError(f"unknown magnitude(s) for condition {name!r}: {', '.join(bad)}")
        cond = dataclasses.replace(cond, **overrides)
    return cond


def magnitudes(cond: SeenCondition) -> dict[str, Any]:
    """The condition's named magnitudes as a JSON-friendly dict."""
    out = {}
    for f in dataclasses.fields(cond):
        v = getattr(cond, f.name)
        out[f.name] = (
            [list(t) for t in v] if f.name == "tints" else (list(v) if isinstance(v, tuple) else v)
        )
    return out
