"""Typed configuration of the policy, its objective and its training, with presets as data.

Nothing here imports torch, so the CLI can validate a preset or a setting before paying for it.

* `LossWeights` holds the scalar weight of every term of
  L = L_diff + λ_BC·L_BC + λ_J·L_J + λ_C·L_C + λ_eqv·L_eqv + λ_G·L_generic.
* `setting_weights(name)` gives this project's default weights for each Table I setting; a
  protocol that declares its own weights passes a `LossWeights` to `train` explicitly.
* `PRESETS` holds the presets (`smoke`, `cpu`, `cpu-object` and its variants, `cpu-image`,
  `paper`) as plain nested dicts;
  `preset(name)` turns one into a `TrainConfig`.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import asdict, dataclass, field
from typing import Any

from mpreg.ledger.errors import MpregError
from mpreg.ledger.vocabulary import SETTINGS

# ----------------------------------------------------------------------------- loss weights


@dataclass(frozen=True)
class LossWeights:
    """Weight of every auxiliary term (L_diff always has weight 1).

    A term with weight 0 is not computed at all, so a setting enables exactly its terms.
    `generic` multiplies L_generic, which is already strength-matched to L_J (see
    `mpreg.policy.regularizers.generic_matching_scale`): `generic == jerk` means "as strong as
    the minimum-jerk prior" under the documented matching rule.
    """

    bc: float = 0.0
    jerk: float = 0.0
    curvature: float = 0.0
    generic: float = 0.0
    eqv: float = 0.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, int | float) or v != v or v < 0 or v == float("inf"):
                raise MpregError(f"loss weight {f.name} must be a finite number >= 0, got {v!r}")

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LossWeights:
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise MpregError(f"unknown loss weight(s): {', '.join(sorted(unknown))}")
        return cls(**{k: float(v) for k, v in d.items()})

    def active(self) -> tuple[str, ...]:
        """Names of the auxiliary terms with non-zero weight."""
        return tuple(k for k, v in asdict(self).items() if v > 0)


# Default strengths shared by every setting (held fixed across Table I).
DEFAULT_BC = 0.1
DEFAULT_EQV = 0.1
# Motion-prior strengths. L_J is computed on positions in millimetres (see
# RegularizerConfig.length_unit_m); L_C is dimensionless; L_generic is matched to L_J.
# λ_J: the sim's demonstrations have translation increments of about ±6 mm/step, so the trace
# of L_J's quadratic form in the normalised chunk is 6·Σ s_d² ≈ 650 mm²; λ_J = 3e-4 makes
# λ_J·L_J about 0.2× an MSE on the normalised chunk (docs/policy.md, "Strength").
DEFAULT_JERK = 3e-4
DEFAULT_CURVATURE = 0.1

# setting -> which motion terms are on (bc and eqv are on in every setting).
SETTING_TERMS: dict[str, tuple[str, ...]] = {
    "full": ("jerk", "curvature"),
    "jerk_only": ("jerk",),
    "curvature_only": ("curvature",),
    "neither": (),
    "generic": ("generic",),
}
assert set(SETTING_TERMS) == set(SETTINGS)


def check_setting(name: str) -> str:
    if name not in SETTING_TERMS:
        raise MpregError(f"unknown setting {name!r}; expected one of: {', '.join(SETTING_TERMS)}")
    return name


def setting_weights(name: str) -> LossWeights:
    """This project's default loss weights for a Table I setting."""
    terms = SETTING_TERMS[check_setting(name)]
    return LossWeights(
        bc=DEFAULT_BC,
        eqv=DEFAULT_EQV,
        jerk=DEFAULT_JERK if "jerk" in terms else 0.0,
        curvature=DEFAULT_CURVATURE if "curvature" in terms else 0.0,
        # strength-matched to the jerk prior: same weight as λ_J (see LossWeights)
        generic=DEFAULT_JERK if "generic" in terms else 0.0,
    )


# ----------------------------------------------------------------------------- configs


@dataclass
class PolicyConfig:
    """Architecture and diffusion settings (everything needed to rebuild the network)."""

    obs_mode: str = "state"  # "state" (low-dimensional incl. privileged) or "image"
    obs_horizon: int = 2
    pred_horizon: int = 16
    action_horizon: int = 8
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    num_inference_steps: int = 10
    # DDIM variant (policy/diffusion.py): False = Chi et al.'s configuration (diffusers'
    # use_clipped_model_output=False). The default True is what checkpoints written before
    # this field existed sampled with, so they still act as they did; presets set False.
    ddim_clipped_eps: bool = True
    # temporal U-Net
    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 64
    # state encoder (MLP, per observation step)
    state_hidden: tuple[int, ...] = (128,)
    state_feature_dim: int = 64
    # Length scales (m) of the squashed pairwise point differences added to the state
    # encoder's input (DiffusionPolicy.state_features); empty = none.
    relative_scales_m: tuple[float, ...] = ()
    # Object-centric observations (policy/frames.py): express states and actions in the frame
    # of the state object with this name prefix (e.g. "source_": the strip's source socket);
    # "" = the robot's base frame.
    task_frame: str = ""
    # Contact features (sim/contact.py): scales (N, m, m) of tanh(feature / scale) for the
    # approach-axis wrist force, the pin depth below the target rim and the pin's lateral
    # distance from the bore axis, appended to the state encoder's input; empty = none.
    # Left out of to_dict() when empty, so configs and checkpoints from before are unchanged.
    contact_scales: tuple[float, ...] = ()
    # image encoder (ResNet-18 with GroupNorm and spatial softmax)
    image_size: tuple[int, int] = (96, 96)  # expected input (H, W)
    image_crop: tuple[int, int] = (84, 84)
    image_feature_dim: int = 64
    spatial_softmax_keypoints: int = 32
    resnet_base_width: int = 64  # 64 = standard ResNet-18 (~11.2M parameters in the trunk)
    image_trunk: str = "resnet18"  # or "small" (nets.SmallConvTrunk, the cpu-image preset)
    image_channels: tuple[int, ...] = (32, 32, 64, 64)  # the small trunk's layers

    def __post_init__(self) -> None:
        if self.obs_mode not in ("state", "image"):
            raise MpregError(f"obs_mode must be 'state' or 'image', got {self.obs_mode!r}")
        if not 1 <= self.action_horizon <= self.pred_horizon:
            raise MpregError("action_horizon must be in [1, pred_horizon]")
        if self.pred_horizon < 4:
            raise MpregError("pred_horizon must be at least 4 (third differences)")
        if self.beta_schedule != "squaredcos_cap_v2":
            raise MpregError("only the squaredcos_cap_v2 beta schedule is implemented")
        self.down_dims = tuple(self.down_dims)
        self.state_hidden = tuple(self.state_hidden)
        self.relative_scales_m = tuple(float(x) for x in self.relative_scales_m)
        if any(x <= 0 for x in self.relative_scales_m):
            raise MpregError("relative_scales_m must be positive length scales (m)")
        self.contact_scales = tuple(float(x) for x in self.contact_scales)
        if self.contact_scales and (
            len(self.contact_scales) != 3 or any(not x > 0 for x in self.contact_scales)
        ):
            raise MpregError("contact_scales must be three positive scales (N, m, m) or empty")
        self.image_size = tuple(self.image_size)
        self.image_crop = tuple(self.image_crop)
        self.image_channels = tuple(self.image_channels)
        if self.image_trunk not in ("resnet18", "small"):
            raise MpregError(f"image_trunk must be 'resnet18' or 'small', got {self.image_trunk!r}")


@dataclass
class RegularizerConfig:
    """Conventions of the regularizers (see docs/policy.md and regularizers.py)."""

    length_unit_m: float = 1e-3  # positions for L_J / L_C are expressed in millimetres
    curvature_floor: float = 1e-3  # numerical floor on normalised curvature κ̃ before κ̃^(-1/3)
    curvature_mask: float = 1e-2  # samples with κ̃ below this (rad/step) are masked out
    speed_mask_frac: float = 0.05  # mask samples slower than this fraction of chunk mean speed
    speed_mask_abs: float = 0.05  # ... or slower than this (length units per step)
    eqv_axis: str = "z"  # rotation axis of g: "z" (gravity axis) or "any" (uniform random)
    eqv_max_angle_deg: float = 5.0  # bound of the random SE(3) rotation angle
    eqv_max_translation_m: float = 0.01  # bound of the random SE(3) translation (ball)
    increment_frame: str = "base"  # action increments expressed in the base frame
    wrench_frame: str = "tool"  # wrench expressed in the tool frame (invariant under g)

    def __post_init__(self) -> None:
        if self.eqv_axis not in ("z", "any"):
            raise MpregError("eqv_axis must be 'z' or 'any'")
        if self.increment_frame not in ("base", "tool"):
            raise MpregError("increment_frame must be 'base' or 'tool'")
        if self.wrench_frame not in ("base", "tool"):
            raise MpregError("wrench_frame must be 'base' or 'tool'")


@dataclass
class TrainConfig:
    """Everything that determines a training run except setting, seed, weights and data."""

    preset: str = "custom"
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    reg: RegularizerConfig = field(default_factory=RegularizerConfig)
    iterations: int = 1000
    batch_size: int = 64
    lr: float = 1e-4
    betas: tuple[float, float] = (0.95, 0.999)
    weight_decay: float = 1e-6
    warmup_steps: int = 100
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    checkpoint_every: int = 500
    log_every: int = 50
    grad_clip: float = 0.0  # 0: no clipping
    # Input noise (issue 23 item 3): std in metres of a Gaussian offset added to each observed
    # point (end effector, plug, sockets) of a training window, one offset per point and window
    # (its motion over the window unchanged), drawn from the run's generator; labels unchanged.
    # Input-noise regularisation (Bishop 1995), not a label-consistent augmentation. 0: off.
    obs_noise_m: float = 0.0
    device: str = "cpu"
    num_threads: int = 0  # 0: leave torch's default

    def __post_init__(self) -> None:
        if isinstance(self.policy, dict):
            self.policy = PolicyConfig(**self.policy)
        if isinstance(self.reg, dict):
            self.reg = RegularizerConfig(**self.reg)
        self.betas = tuple(self.betas)
        if self.iterations < 1:
            raise MpregError("iterations must be >= 1")
        if self.batch_size < 1:
            raise MpregError("batch_size must be >= 1")
        noise = self.obs_noise_m
        if (
            isinstance(noise, bool)
            or not isinstance(noise, int | float)
            or not (math.isfinite(noise) and noise >= 0.0)
        ):
            raise MpregError("obs_noise_m must be a finite number >= 0 (metres)")
        self.obs_noise_m = float(noise)
        if self.obs_noise_m > 0 and self.policy.obs_mode != "state":
            raise MpregError("obs_noise_m needs state observations (images would not follow)")

    def to_dict(self) -> dict[str, Any]:
        d = _lists(asdict(self))
        if not d["policy"]["contact_scales"]:  # options added later: absent when off
            del d["policy"]["contact_scales"]
        if not d["obs_noise_m"]:
            del d["obs_noise_m"]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        d = copy.deepcopy(d)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise MpregError(f"unknown TrainConfig field(s): {', '.join(sorted(unknown))}")
        return cls(**d)

    def replace(self, **changes: Any) -> TrainConfig:
        d = self.to_dict()
        for k, v in changes.items():
            if k in ("policy", "reg") and isinstance(v, dict):
                d[k].update(v)
            else:
                d[k] = v
        return TrainConfig.from_dict(d)


def _lists(obj: Any) -> Any:
    """Tuples -> lists recursively, so a config round-trips through JSON unchanged."""
    if isinstance(obj, dict):
        return {k: _lists(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_lists(v) for v in obj]
    return obj


# ----------------------------------------------------------------------------- presets (data)

PRESETS: dict[str, dict[str, Any]] = {
    # Seconds: for tests. Tiny network, few iterations.
    "smoke": {
        "policy": {
            "obs_mode": "state",
            "ddim_clipped_eps": False,
            "down_dims": [16, 32],
            "kernel_size": 3,
            "n_groups": 4,
            "diffusion_step_embed_dim": 16,
            "state_hidden": [32],
            "state_feature_dim": 16,
        },
        "iterations": 40,
        "batch_size": 16,
        "lr": 1e-3,
        "warmup_steps": 5,
        "checkpoint_every": 20,
        "log_every": 5,
    },
    # State observations; about 10 minutes per setting on 2 CPU cores.
    "cpu": {
        # Measured (docs/policy.md): 12k iterations take ~7.5 min on one core (two trainings
        # side by side on 2 cores); the 3-level [32, 64, 128] U-Net at batch 32 fitted the 15
        # demonstrations too slowly for that budget. The squashed point differences at 1 and
        # 5 cm took `seen` success from 4/20 to 11/20 at the same budget (the failures had
        # stopped 3-7 mm beside the bore); 10/20 for each study checkpoint (docs/policy.md).
        # Frozen: the locked v2.0.0 protocol names it, so it keeps the DDIM variant its
        # study's checkpoints sampled with (ε recomputed from the clipped x̂₀).
        "policy": {
            "obs_mode": "state",
            "ddim_clipped_eps": True,
            "down_dims": [32, 64],
            "kernel_size": 5,
            "n_groups": 8,
            "diffusion_step_embed_dim": 32,
            "state_hidden": [128],
            "state_feature_dim": 64,
            "relative_scales_m": [0.01, 0.05],
        },
        "iterations": 12000,
        "batch_size": 64,
        "lr": 1e-3,
        "warmup_steps": 200,
        "checkpoint_every": 2000,
        "log_every": 100,
        "ema_max_decay": 0.999,
        "num_threads": 1,
    },
    # Eye-in-hand RGB (64 px, crop 56) + proprioception, no privileged state, on one CPU
    # thread: the small GroupNorm trunk with spatial softmax (docs/policy.md, "cpu-image").
    "cpu-image": {
        "policy": {
            "obs_mode": "image",
            "ddim_clipped_eps": False,
            "down_dims": [32, 64],
            "kernel_size": 5,
            "n_groups": 8,
            "diffusion_step_embed_dim": 32,
            "state_hidden": [128],
            "state_feature_dim": 64,
            "image_size": [64, 64],
            "image_crop": [56, 56],
            "image_feature_dim": 64,
            "spatial_softmax_keypoints": 32,
            "image_trunk": "small",
            "image_channels": [16, 32, 32, 32],
        },
        "iterations": 12000,
        "batch_size": 32,
        "lr": 1e-3,
        "warmup_steps": 200,
        "checkpoint_every": 1000,
        "log_every": 100,
        "ema_max_decay": 0.999,
        "num_threads": 1,
    },
    # Image observations, ResNet-18 trunk, for a GPU (paper: 100k-200k iterations).
    "paper": {
        "policy": {
            "obs_mode": "image",
            "ddim_clipped_eps": False,
            "down_dims": [256, 512, 1024],
            "kernel_size": 5,
            "n_groups": 8,
            "diffusion_step_embed_dim": 128,
            "state_hidden": [256],
            "state_feature_dim": 64,
            "image_size": [96, 96],
            "image_crop": [84, 84],
            "image_feature_dim": 64,
            "spatial_softmax_keypoints": 32,
            "resnet_base_width": 64,
        },
        "iterations": 100000,
        "batch_size": 64,
        "lr": 1e-4,
        "warmup_steps": 500,
        "checkpoint_every": 5000,
        "log_every": 100,
        "device": "cuda",
    },
}


def _variant(base: dict[str, Any], **changes: Any) -> dict[str, Any]:
    """A preset that differs from ``base`` only in ``changes`` (``policy`` merged key by key)."""
    d = copy.deepcopy(base)
    for k, v in changes.items():
        if k == "policy":
            d["policy"].update(v)
        else:
            d[k] = v
    return d


# The cpu preset with object-centric observations (policy/frames.py): states and action
# increments in the frame of the strip's source socket, so a displaced strip (`pose`) is no
# extrapolation; twice the cpu preset's iterations (at most 2x its training cost, measured
# side by side: docs/policy.md, "Competence"); Chi et al.'s DDIM variant.
PRESETS["cpu-object"] = _variant(
    PRESETS["cpu"],
    policy={"task_frame": "source_", "ddim_clipped_eps": False},
    iterations=24000,
)


# cpu-object with contact features (sim/contact.py, issue 23 item 2): tanh(F / 1 N) of the
# approach-axis wrist force (a pin resting on the strip presses with ~1 N under the soft
# gains), tanh(depth / 3 mm) of the pin tip below the target rim and tanh(lateral / 2 mm) of
# its distance from the bore axis: the regime where "beside the bore" and "entering it" differ.
PRESETS["cpu-object-contact"] = _variant(
    PRESETS["cpu-object"], policy={"contact_scales": [1.0, 0.003, 0.002]}
)


# Issue 23's best state configuration (docs/policy.md, "Competence, second attempt",
# `rc-noise-48k`): cpu-object-contact trained on the recovery demonstrations
# (data/demos/seen-recovery-n15-seed0) with 0.5 mm Gaussian input noise on the observed points,
# for twice cpu-object's iterations (twice its training cost: the target's limit); the warm-up
# as before, the cosine over the whole budget. The demonstrations are the protocol's pin, not
# the preset's: trained on seen-n15-seed0 it is another configuration, never measured.
PRESETS["cpu-recovery"] = _variant(
    PRESETS["cpu-object-contact"], obs_noise_m=0.0005, iterations=48000
)


def preset(name: str, **overrides: Any) -> TrainConfig:
    """The TrainConfig of a named preset, with optional top-level overrides."""
    if name not in PRESETS:
        raise MpregError(f"unknown preset {name!r}; expected one of: {', '.join(PRESETS)}")
    d = copy.deepcopy(PRESETS[name])
    d["preset"] = name
    cfg = TrainConfig.from_dict(d)
    return cfg.replace(**overrides) if overrides else cfg
