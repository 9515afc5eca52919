"""The protocol's content as frozen dataclasses, and the vocabularies its fields take.

Only data and accessors live here: ``protocol_parse`` builds a ``Protocol`` from TOML (and
validates it), ``protocol_canonical`` turns one into the text that is hashed and locked.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from mpreg.ledger.errors import MpregError

WEIGHT_KEYS: tuple[str, ...] = ("bc", "jerk", "curvature", "generic", "eqv")
# Motion-prior terms a setting switches on; bc and eqv are the shared imitation/consistency terms.
REGULARIZERS: tuple[str, ...] = ("jerk", "curvature", "generic")
ALTERNATIVES: tuple[str, ...] = ("larger", "smaller", "two-sided")
TESTS: tuple[str, ...] = ("score", "wald", "agresti-caffo", "fisher")
INTERVALS: tuple[str, ...] = ("newcombe", "score", "wald", "agresti-caffo")
OBSERVATIONS: tuple[str, ...] = ("image", "state")
ACTS_ON: tuple[str, ...] = ("image", "physics")
# What each canonical condition perturbs (a condition with an empty list is the reference).
DEFAULT_ACTS_ON: dict[str, tuple[str, ...]] = {
    "seen": (),
    "geometry": ("physics",),
    "pose": ("physics",),
    "lighting": ("image",),
}
INTERRUPTION_RULES: tuple[str, ...] = ("rerun", "record")
STOPPING_RULES: tuple[str, ...] = ("fixed",)
ADJUSTMENTS: tuple[str, ...] = ("holm", "none")
# The value of design.demos_sha256 that leaves the dataset unpinned (smoke runs before demos).
ANY_DEMOS = "any"


@dataclass(frozen=True)
class Identity:
    title: str
    version: str
    authors: tuple[str, ...]
    replicates: str
    description: str = ""
    # optional: the public registration (OSF URL or DOI); absent from the canonical text when
    # unset, so every protocol without it keeps its text and hash
    registration: str | None = None


@dataclass(frozen=True)
class Hypothesis:
    """A comparison of two settings' success rates: treatment minus control."""

    name: str
    treatment: str
    control: str
    alternative: str = "larger"  # larger: treatment > control; smaller; two-sided
    alpha: float = 0.05
    test: str = "score"
    interval: str = "newcombe"
    confidence: float = 0.95  # two-sided interval reported with every estimate
    statement: str = ""

    @property
    def one_sided(self) -> bool:
        return self.alternative != "two-sided"


@dataclass(frozen=True)
class Conventions:
    """The regularizer conventions the paper left open (names match RegularizerConfig)."""

    length_unit_m: float = 1e-3
    speed_normalisation: str = "chunk_mean_speed"
    curvature_normalisation: str = "times_chunk_mean_speed"
    near_zero_curvature: str = "mask_below_curvature_mask_then_floor"
    curvature_floor: float = 1e-3
    curvature_mask: float = 1e-2
    speed_mask_frac: float = 0.05
    speed_mask_abs: float = 0.05
    alpha_fit: str = "closed_form_least_squares_detached"
    generic_penalty: str = "first_difference_all_action_dims_strength_matched_to_jerk"

    # Numeric conventions a checkpoint's config["reg"] must reproduce exactly.
    NUMERIC = (
        "length_unit_m", "curvature_floor", "curvature_mask", "speed_mask_frac", "speed_mask_abs",
    )  # fmt: skip


@dataclass(frozen=True)
class Setting:
    name: str
    regularizers: tuple[str, ...]
    weights: dict[str, float]
    label: str = ""
    description: str = ""


@dataclass(frozen=True)
class Condition:
    name: str
    acts_on: tuple[str, ...]
    magnitudes: dict[str, Any]
    description: str = ""


@dataclass(frozen=True)
class Design:
    trials_per_cell: int
    training_runs_per_setting: int
    training_seeds: tuple[int, ...]
    demonstrations: int
    demos_sha256: str  # 64 hex digits, or "any" (unpinned: only for smoke runs)
    observation: str
    policy_preset: str
    # optional: how the runs are trained ("solo" | "ensemble"); None = not declared (solo).
    # Listed in the canonical text only when set, so protocols without it hash as before.
    training_mode: str | None = None
    ensemble_size: int | None = None  # with training_mode "ensemble": up to K runs per batch

    @property
    def demos_pinned(self) -> bool:
        return self.demos_sha256 != ANY_DEMOS

    @property
    def mode(self) -> str:
        """The declared training mode, "solo" when the protocol does not declare one."""
        return self.training_mode or "solo"

    def declared_mode(self) -> dict[str, Any]:
        """The optional training-mode keys that are set (for the canonical text)."""
        out: dict[str, Any] = {}
        if self.training_mode is not None:
            out["training_mode"] = self.training_mode
        if self.ensemble_size is not None:
            out["ensemble_size"] = self.ensemble_size
        return out


@dataclass(frozen=True)
class Criteria:
    """Success and abort criteria; field names match mpreg.sim.env.EnvConfig."""

    task_budget_s: float
    seat_tolerance_m: float
    dwell_s: float
    force_limit_n: float
    workspace_low: tuple[float, float, float]
    workspace_high: tuple[float, float, float]

    def to_dict(self) -> dict[str, Any]:
        return {
            "task_budget_s": self.task_budget_s,
            "seat_tolerance_m": self.seat_tolerance_m,
            "dwell_s": self.dwell_s,
            "force_limit_n": self.force_limit_n,
            "workspace_low": list(self.workspace_low),
            "workspace_high": list(self.workspace_high),
        }


@dataclass(frozen=True)
class Randomisation:
    seed: int
    scheme: str = "blocked"


@dataclass(frozen=True)
class Blinding:
    enabled: bool = True
    code_length: int = 4
    description: str = "the evaluator sees blinding codes, never setting names"


@dataclass(frozen=True)
class Stopping:
    rule: str = "fixed"
    description: str = "fixed sample size: every scheduled slot is run; no interim analysis"


@dataclass(frozen=True)
class Exclusions:
    reasons: tuple[str, ...] = ()
    description: str = ""


@dataclass(frozen=True)
class Interruption:
    rule: str = "rerun"  # rerun: the slot is run again; record: logged as an aborted failure
    description: str = ""


@dataclass(frozen=True)
class SampleSize:
    p0: float
    p1: float
    target_power: float = 0.8
    rationale: str = ""


ANALYSIS_UNITS = ("trial", "run")
RUN_TESTS = ("permutation", "glmm", "cr2")  # analysis.primary_test when unit = "run"


@dataclass(frozen=True)
class Analysis:
    secondary_adjustment: str = "holm"
    consistency_alpha: float = 0.05
    original_counts: str = "paper/fig2_counts.csv"  # under mpreg.data
    # optional (absent: today's trial-level reading; canonical text lists them only if set)
    unit: str = "trial"  # the unit of inference: "trial" or "run" (the training run)
    primary_test: str = ""  # with unit "run": permutation | glmm | cr2 ("" = permutation)
    equivalence_margin: float | None = None  # TOST margin for the primary, proportion points
    original_effect: float | None = None  # the original's primary effect (proportion points)

    def declared(self) -> dict[str, Any]:
        """The optional keys that are set (what canonical text adds; empty by default)."""
        out: dict[str, Any] = {}
        if self.unit != "trial":
            out["unit"] = self.unit
        if self.primary_test:
            out["primary_test"] = self.primary_test
        if self.equivalence_margin is not None:
            out["equivalence_margin"] = self.equivalence_margin
        if self.original_effect is not None:
            out["original_effect"] = self.original_effect
        return out


@dataclass(frozen=True)
class Protocol:
    identity: Identity
    primary: Hypothesis
    secondary: tuple[Hypothesis, ...]
    conventions: Conventions
    settings: tuple[Setting, ...]
    conditions: tuple[Condition, ...]
    design: Design
    criteria: Criteria
    randomisation: Randomisation
    blinding: Blinding = field(default_factory=Blinding)
    stopping: Stopping = field(default_factory=Stopping)
    exclusions: Exclusions = field(default_factory=Exclusions)
    interruption: Interruption = field(default_factory=Interruption)
    sample_size: SampleSize | None = None
    analysis: Analysis = field(default_factory=Analysis)
    our_choices: tuple[str, ...] = ()

    # -------------------------------------------------------------- accessors
    @property
    def title(self) -> str:
        return self.identity.title

    @property
    def version(self) -> str:
        return self.identity.version

    @property
    def setting_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.settings)

    @property
    def condition_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.conditions)

    @property
    def hypotheses(self) -> tuple[Hypothesis, ...]:
        return (self.primary, *self.secondary)

    def setting(self, name: str) -> Setting:
        for s in self.settings:
            if s.name == name:
                return s
        raise MpregError(f"protocol has no setting {name!r}")

    def condition(self, name: str) -> Condition:
        for c in self.conditions:
            if c.name == name:
                return c
        raise MpregError(f"protocol has no condition {name!r}")

    def training_seed(self, training_run: int) -> int:
        """The training seed of a slot's training run (index into design.training_seeds)."""
        return self.design.training_seeds[training_run]

    def trials_per_setting(self) -> int:
        return self.design.trials_per_cell * len(self.conditions)

    def env_criteria(self) -> dict[str, Any]:
        """Success and abort criteria as ``EnvConfig`` keyword arguments."""
        return self.criteria.to_dict()

    def inert_conditions(self) -> tuple[str, ...]:
        """Conditions whose perturbation cannot reach the policy in the declared observation
        mode (lighting, which changes only the image, under state observations)."""
        if self.design.observation == "image":
            return ()
        return tuple(c.name for c in self.conditions if c.acts_on and set(c.acts_on) <= {"image"})

    def run_params(self, condition: str, sha256: str | None = None) -> dict[str, Any]:
        """What a trial run under this protocol stores in ``run_params`` (compared by check)."""
        out: dict[str, Any] = {
            "criteria": self.criteria.to_dict(),
            "condition": {
                "name": condition,
                "magnitudes": dict(self.condition(condition).magnitudes),
            },
            "observation": self.design.observation,
        }
        if sha256 is not None:
            out["protocol_sha256"] = sha256
        return out

    def to_dict(self) -> dict[str, Any]:
        """The full protocol as plain TOML-able data (the canonical form)."""
        from mpreg.ledger.protocol_canonical import protocol_dict

        return protocol_dict(self)
