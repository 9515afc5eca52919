"""Contact the policy can see: what tells "pressing beside the bore" from "entering it".

The state (`sim/observation.py`) carries the raw ingredients: the wrist force in the sensor
frame, whose z axis is the tool's approach axis (`ft_site` and `tcp` share the gripper body's
orientation), and the plug and target poses. But it carries them at the wrong scale for this
distinction: the force is min-max normalised over whole trajectories (about ±15 N), so the
0.5-1.5 N of a pin resting on the strip is ~0.05 in normalised units; the pin's depth is only
implicit in ``plug_z - target_z``, which sits near the pin length (20 mm) in both states, where
the policy's squashed point differences (tanh(d / 1 cm)) are saturated: 0.964 resting on the
rim, 0.958 one millimetre into the bore.

`contact_features` computes three named quantities from the raw state vector, by name, for
numpy arrays and torch tensors alike (only indexing and arithmetic):

* ``contact_approach_force_n``: the wrist force along the approach axis, pushing back on the
  tool (N; > 0 when the pin presses on something);
* ``contact_pin_depth_m``: how far the pin tip is below the target bore's rim (m; 0 at the rim,
  > 0 inside, < 0 above), the tip taken ``pin_length_m`` down the plug's axis from the plug
  frame's origin (the pin's base);
* ``contact_pin_lateral_m``: the tip's horizontal distance from the target bore's axis (m).

All three are invariant to planar rigid motions of the scene and to common translations, so
they keep the task frame's equivariance (`policy/frames.py`) and the consistency term's.
``pin_length_m`` is the nominal (seen) pin, 20 mm: in the `geometry` condition (25 mm pin) the
depth reads 5 mm shallower than it is; the lateral distance is then off by the tilt only.
`PolicyConfig.contact_scales` appends tanh(feature / scale) to the state encoder's input.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from mpreg.ledger.errors import MpregError

CONTACT_NAMES: tuple[str, ...] = (
    "contact_approach_force_n",
    "contact_pin_depth_m",
    "contact_pin_lateral_m",
)
NOMINAL_PIN_LENGTH_M = 0.020  # the seen plug's pin (sim/model.py Geometry.pin_length)
NEEDED: tuple[str, ...] = (
    "wrench_fz",
    "target_x",
    "target_y",
    "target_z",
    "plug_x",
    "plug_y",
    "plug_z",
    "plug_r11",
    "plug_r21",
    "plug_r31",
    "plug_r12",
    "plug_r22",
    "plug_r32",
)


def contact_indices(names: Sequence[str]) -> list[int]:
    """Indices of the state entries the features need (MpregError naming what is missing)."""
    missing = [n for n in NEEDED if n not in names]
    if missing:
        raise MpregError(
            f"contact features need the state entries {', '.join(missing)} "
            "(the privileged state of obs_mode 'state')"
        )
    return [list(names).index(n) for n in NEEDED]


def contact_features(
    state: Any, names: Sequence[str], pin_length_m: float = NOMINAL_PIN_LENGTH_M
) -> list[Any]:
    """The three contact quantities of `CONTACT_NAMES` for a raw state (..., S), each (...),
    as a list (stack them with ``np.stack`` / ``torch.stack`` on the last axis)."""
    ix = contact_indices(names)
    fz, tx, ty, tz, px, py, pz, r11, r21, r31, r12, r22, r32 = (state[..., i] for i in ix)
    # third column of the plug rotation = first column x second column: the pin's axis
    ax = r21 * r32 - r31 * r22
    ay = r31 * r12 - r11 * r32
    az = r11 * r22 - r21 * r12
    tip_x, tip_y, tip_z = px - pin_length_m * ax, py - pin_length_m * ay, pz - pin_length_m * az
    dx, dy = tip_x - tx, tip_y - ty
    lateral = (dx * dx + dy * dy + 1e-12) ** 0.5
    return [fz, tz - tip_z, lateral]
