"""The preregistered protocol: a TOML file, validated into typed dataclasses, locked by hash.

``load_protocol(path_or_text)`` parses and validates; every error is an ``MpregError`` that
names the offending key (``settings.full.weights.jerk: must be a number >= 0``).
``canonical_text(protocol)`` is the normalised TOML (every default filled in, comments
dropped, keys in a fixed order) that ``mpreg replicate init`` stores in the ledger;
``protocol_sha256`` is the sha256 of that text. Editing a comment does not change the hash;
changing any value does. The schema is documented in ``docs/protocol.md``.

What the trial runner needs from a locked protocol (``locked_protocol(ledger)``):

* ``protocol.setting(name).weights`` — the exact loss weights (``LossWeights`` field names);
* ``protocol.training_seed(slot["training_run"])`` — which checkpoint a slot uses;
* ``protocol.run_params(condition)`` — the JSON the runner stores in a trial's ``run_params``
  (criteria as ``EnvConfig`` field names, the condition's magnitudes, the observation mode);
* ``protocol.env_criteria()`` and ``protocol.condition(name).magnitudes``.
"""

from __future__ import annotations

import hashlib
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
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
_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_NAME = re.compile(r"^[a-z][a-z0-9_]{0,63}$")


def _err(key: str, message: str) -> MpregError:
    return MpregError(f"{key}: {message}")


class _Table:
    """A TOML table being read: typed getters, and every key not read is an error."""

    def __init__(self, data: Any, path: str) -> None:
        if not isinstance(data, Mapping):
            raise _err(path, "must be a table")
        self.data = dict(data)
        self.path = path
        self.seen: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = ..., required: bool = True) -> Any:
        self.seen.add(name)
        if name in self.data:
            return self.data[name]
        if default is not ...:
            return default
        raise _err(self.key(name), "missing")

    def table(self, name: str, required: bool = True) -> _Table:
        value = self.raw(name, default=... if required else {})
        return _Table(value, self.key(name))

    def str(self, name: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> str:
        v = self.raw(name, default)
        if not isinstance(v, str):
            raise _err(self.key(name), "must be a string")
        if choices is not None and v not in choices:
            raise _err(self.key(name), f"must be one of {', '.join(choices)}, got {v!r}")
        return v

    def text(self, name: str, default: Any = ...) -> str:
        v = self.str(name, default)
        if default is ... and not v.strip():
            raise _err(self.key(name), "must not be empty")
        return v

    def int(self, name: str, default: Any = ..., minimum: int | None = None) -> int:
        v = self.raw(name, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise _err(self.key(name), "must be an integer")
        if minimum is not None and v < minimum:
            raise _err(self.key(name), f"must be an integer >= {minimum}")
        return v

    def num(
        self,
        name: str,
        default: Any = ...,
        minimum: float | None = None,
        positive: bool = False,
        below: float | None = None,
    ) -> float:
        v = self.raw(name, default)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            what = "> 0" if positive else (f">= {minimum:g}" if minimum is not None else "")
            raise _err(self.key(name), f"must be a number{' ' + what if what else ''}")
        if positive and v <= 0:
            raise _err(self.key(name), "must be a number > 0")
        if minimum is not None and v < minimum:
            raise _err(self.key(name), f"must be a number >= {minimum:g}")
        if below is not None and v >= below:
            raise _err(self.key(name), f"must be a number < {below:g}")
        return float(v)

    def bool(self, name: str, default: Any = ...) -> bool:
        v = self.raw(name, default)
        if not isinstance(v, bool):
            raise _err(self.key(name), "must be true or false")
        return v

    def strs(self, name: str, default: Any = ..., choices: tuple[str, ...] | None = None):
        v = self.raw(name, default)
        if not isinstance(v, list | tuple) or not all(isinstance(x, str) for x in v):
            raise _err(self.key(name), "must be a list of strings")
        if choices is not None:
            for x in v:
                if x not in choices:
                    raise _err(self.key(name), f"{x!r} is not one of {', '.join(choices)}")
        if len(set(v)) != len(v):
            raise _err(self.key(name), "has duplicates")
        return tuple(v)

    def vec3(self, name: str) -> tuple[float, float, float]:
        v = self.raw(name)
        if (
            not isinstance(v, list)
            or len(v) != 3
            or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
            or not all(math.isfinite(x) for x in v)
        ):
            raise _err(self.key(name), "must be a list of 3 numbers (x, y, z in metres)")
        return tuple(float(x) for x in v)  # type: ignore[return-value]

    def done(self) -> None:
        extra = [k for k in self.data if k not in self.seen]
        if extra:
            raise _err(self.key(extra[0]), "unknown key")


# ----------------------------------------------------------------------------- dataclasses


@dataclass(frozen=True)
class Identity:
    title: str
    version: str
    authors: tuple[str, ...]
    replicates: str
    description: str = ""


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

    @property
    def demos_pinned(self) -> bool:
        return self.demos_sha256 != ANY_DEMOS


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


@dataclass(frozen=True)
class Analysis:
    secondary_adjustment: str = "holm"
    consistency_alpha: float = 0.05
    original_counts: str = "paper/fig2_counts.csv"  # under mpreg.data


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
        return _to_dict(self)


# ----------------------------------------------------------------------------- parsing


def _hypothesis(t: _Table, settings: tuple[str, ...], default_name: str) -> Hypothesis:
    h = Hypothesis(
        name=t.str("name", default_name),
        treatment=t.str("treatment"),
        control=t.str("control"),
        alternative=t.str("alternative", "larger", ALTERNATIVES),
        alpha=t.num("alpha", 0.05, positive=True, below=0.5),
        test=t.str("test", "score", TESTS),
        interval=t.str("interval", "newcombe", INTERVALS),
        confidence=t.num("confidence", 0.95, positive=True, below=1.0),
        statement=t.str("statement", ""),
    )
    for k in ("treatment", "control"):
        if getattr(h, k) not in settings:
            raise _err(t.key(k), f"unknown setting {getattr(h, k)!r}")
    if h.treatment == h.control:
        raise _err(t.key("control"), "must differ from treatment")
    t.done()
    return h


def _magnitudes(value: Any, key: str) -> dict[str, Any]:
    if not isinstance(value, Mapping):
        raise _err(key, "must be a table of named magnitudes")

    def ok(v: Any) -> bool:
        if isinstance(v, bool | str):
            return True
        if isinstance(v, int | float):
            return math.isfinite(v)
        if isinstance(v, list):
            return all(ok(x) for x in v)
        return False

    for k, v in value.items():
        if not ok(v):
            raise _err(f"{key}.{k}", "must be a number, string, boolean or list of them")
    return dict(value)


def _parse(data: Mapping[str, Any]) -> Protocol:
    root = _Table(data, "")

    ident_t = root.table("identity")
    identity = Identity(
        title=ident_t.text("title"),
        version=ident_t.text("version"),
        authors=ident_t.strs("authors", []),
        replicates=ident_t.str("replicates", ""),
        description=ident_t.str("description", ""),
    )
    ident_t.done()

    # settings first: hypotheses refer to them
    settings_t = root.table("settings")
    if not settings_t.data:
        raise _err("settings", "must declare at least two settings")
    settings: list[Setting] = []
    for name in list(settings_t.data):
        key = settings_t.key(name)
        if not _NAME.match(name):
            raise _err(key, "setting names are lower-case identifiers")
        st = settings_t.table(name)
        wt = st.table("weights")
        weights = {k: wt.num(k, minimum=0.0) for k in WEIGHT_KEYS}
        wt.done()
        regs = st.strs("regularizers", choices=REGULARIZERS)
        for r in REGULARIZERS:
            on = weights[r] > 0
            if on and r not in regs:
                raise _err(st.key("regularizers"), f"omits {r} but weights.{r} is {weights[r]:g}")
            if not on and r in regs:
                raise _err(wt.key(r), f"must be > 0 because regularizers lists {r}")
        settings.append(
            Setting(
                name=name,
                regularizers=tuple(r for r in REGULARIZERS if r in regs),
                weights=weights,
                label=st.str("label", ""),
                description=st.str("description", ""),
            )
        )
        st.done()
    settings_t.done()
    if len(settings) < 2:
        raise _err("settings", "must declare at least two settings")
    names = tuple(s.name for s in settings)
    # The shared terms are held fixed across settings (the paper: supporting components fixed).
    for k in ("bc", "eqv"):
        ref = settings[0].weights[k]
        for s in settings[1:]:
            if s.weights[k] != ref:
                raise _err(
                    f"settings.{s.name}.weights.{k}",
                    f"must equal settings.{settings[0].name}.weights.{k} ({ref:g}): the shared "
                    "terms are held fixed across settings",
                )

    hyp_t = root.table("hypotheses", required=False)
    if hyp_t.has("primary"):
        primary = _hypothesis(hyp_t.table("primary"), names, "primary")
    else:
        hyp_t.seen.add("primary")
        if "jerk_only" not in names or "neither" not in names:
            raise _err("hypotheses.primary", "missing (the default needs jerk_only and neither)")
        primary = Hypothesis(
            name="primary",
            treatment="jerk_only",
            control="neither",
            statement="jerk only has a higher success rate than neither",
        )
    sec_raw = hyp_t.raw("secondary", [])
    if not isinstance(sec_raw, list):
        raise _err("hypotheses.secondary", "must be an array of tables ([[hypotheses.secondary]])")
    secondary = tuple(
        _hypothesis(_Table(x, f"hypotheses.secondary[{i}]"), names, f"secondary_{i + 1}")
        for i, x in enumerate(sec_raw)
    )
    hyp_t.done()
    hnames = [h.name for h in (primary, *secondary)]
    if len(set(hnames)) != len(hnames):
        raise _err("hypotheses", "hypothesis names must be unique")

    conv_t = root.table("conventions", required=False)
    d = Conventions()
    conventions = Conventions(
        length_unit_m=conv_t.num("length_unit_m", d.length_unit_m, positive=True),
        speed_normalisation=conv_t.str("speed_normalisation", d.speed_normalisation),
        curvature_normalisation=conv_t.str("curvature_normalisation", d.curvature_normalisation),
        near_zero_curvature=conv_t.str("near_zero_curvature", d.near_zero_curvature),
        curvature_floor=conv_t.num("curvature_floor", d.curvature_floor, positive=True),
        curvature_mask=conv_t.num("curvature_mask", d.curvature_mask, minimum=0.0),
        speed_mask_frac=conv_t.num("speed_mask_frac", d.speed_mask_frac, minimum=0.0),
        speed_mask_abs=conv_t.num("speed_mask_abs", d.speed_mask_abs, minimum=0.0),
        alpha_fit=conv_t.str("alpha_fit", d.alpha_fit),
        generic_penalty=conv_t.str("generic_penalty", d.generic_penalty),
    )
    conv_t.done()

    cond_t = root.table("conditions")
    conditions: list[Condition] = []
    for name in list(cond_t.data):
        if not _NAME.match(name):
            raise _err(cond_t.key(name), "condition names are lower-case identifiers")
        ct = cond_t.table(name)
        if ct.has("acts_on"):
            acts = ct.strs("acts_on", choices=ACTS_ON)
        elif name in DEFAULT_ACTS_ON:
            acts = DEFAULT_ACTS_ON[name]
        else:
            acts = ct.strs("acts_on", choices=ACTS_ON)  # raises "missing"
        conditions.append(
            Condition(
                name=name,
                acts_on=acts,
                magnitudes=_magnitudes(ct.raw("magnitudes", {}), ct.key("magnitudes")),
                description=ct.str("description", ""),
            )
        )
        ct.done()
    cond_t.done()
    if not conditions:
        raise _err("conditions", "must declare at least one condition")

    des_t = root.table("design")
    runs = des_t.int("training_runs_per_setting", minimum=1)
    seeds = des_t.raw("training_seeds", list(range(runs)))
    if (
        not isinstance(seeds, list)
        or not all(isinstance(x, int) and not isinstance(x, bool) for x in seeds)
        or len(seeds) != runs
        or len(set(seeds)) != len(seeds)
    ):
        raise _err(
            des_t.key("training_seeds"),
            f"must be {runs} distinct integers (one per independent training run)",
        )
    demos_hash = des_t.str("demos_sha256", ANY_DEMOS).strip().lower() or ANY_DEMOS
    if demos_hash != ANY_DEMOS and not _HEX64.match(demos_hash):
        raise _err(des_t.key("demos_sha256"), 'must be 64 hex digits or "any"')
    design = Design(
        trials_per_cell=des_t.int("trials_per_cell", minimum=1),
        training_runs_per_setting=runs,
        training_seeds=tuple(seeds),
        demonstrations=des_t.int("demonstrations", minimum=1),
        demos_sha256=demos_hash,
        observation=des_t.str("observation", choices=OBSERVATIONS),
        policy_preset=des_t.str("policy_preset"),
    )
    des_t.done()

    crit_t = root.table("criteria")
    succ_t, abort_t = crit_t.table("success"), crit_t.table("abort")
    criteria = Criteria(
        task_budget_s=succ_t.num("task_budget_s", positive=True),
        seat_tolerance_m=succ_t.num("seat_tolerance_m", positive=True),
        dwell_s=succ_t.num("dwell_s", minimum=0.0),
        force_limit_n=abort_t.num("force_limit_n", positive=True),
        workspace_low=abort_t.vec3("workspace_low"),
        workspace_high=abort_t.vec3("workspace_high"),
    )
    if any(
        lo >= hi for lo, hi in zip(criteria.workspace_low, criteria.workspace_high, strict=True)
    ):
        raise _err(abort_t.key("workspace_high"), "must exceed workspace_low on every axis")
    succ_t.done()
    abort_t.done()
    crit_t.done()

    rnd_t = root.table("randomisation")
    randomisation = Randomisation(
        seed=rnd_t.int("seed", minimum=0), scheme=rnd_t.str("scheme", "blocked", ("blocked",))
    )
    rnd_t.done()

    bl_t = root.table("blinding", required=False)
    db = Blinding()
    blinding = Blinding(
        enabled=bl_t.bool("enabled", db.enabled),
        code_length=bl_t.int("code_length", db.code_length, minimum=3),
        description=bl_t.str("description", db.description),
    )
    bl_t.done()

    sp_t = root.table("stopping", required=False)
    ds = Stopping()
    stopping = Stopping(
        rule=sp_t.str("rule", ds.rule, STOPPING_RULES),
        description=sp_t.str("description", ds.description),
    )
    sp_t.done()

    ex_t = root.table("exclusions", required=False)
    exclusions = Exclusions(
        reasons=ex_t.strs("reasons", []), description=ex_t.str("description", "")
    )
    ex_t.done()

    in_t = root.table("interruption", required=False)
    interruption = Interruption(
        rule=in_t.str("rule", "rerun", INTERRUPTION_RULES),
        description=in_t.str("description", ""),
    )
    in_t.done()

    sample_size = None
    if root.has("sample_size"):
        ss_t = root.table("sample_size")
        sample_size = SampleSize(
            p0=ss_t.num("p0", positive=True, below=1.0),
            p1=ss_t.num("p1", positive=True, below=1.0),
            target_power=ss_t.num("target_power", 0.8, positive=True, below=1.0),
            rationale=ss_t.str("rationale", ""),
        )
        if sample_size.p0 == sample_size.p1:
            raise _err(ss_t.key("p1"), "must differ from p0")
        ss_t.done()
    else:
        root.seen.add("sample_size")

    an_t = root.table("analysis", required=False)
    da = Analysis()
    analysis = Analysis(
        secondary_adjustment=an_t.str("secondary_adjustment", da.secondary_adjustment, ADJUSTMENTS),
        consistency_alpha=an_t.num(
            "consistency_alpha", da.consistency_alpha, positive=True, below=0.5
        ),
        original_counts=an_t.str("original_counts", da.original_counts),
    )
    an_t.done()

    prov_t = root.table("provenance", required=False)
    our_choices = prov_t.strs("our_choices", [])
    prov_t.done()
    root.done()

    protocol = Protocol(
        identity=identity,
        primary=primary,
        secondary=secondary,
        conventions=conventions,
        settings=tuple(settings),
        conditions=tuple(conditions),
        design=design,
        criteria=criteria,
        randomisation=randomisation,
        blinding=blinding,
        stopping=stopping,
        exclusions=exclusions,
        interruption=interruption,
        sample_size=sample_size,
        analysis=analysis,
        our_choices=our_choices,
    )
    canon = protocol.to_dict()
    for i, path in enumerate(our_choices):
        if not _has_path(canon, path):
            raise _err(f"provenance.our_choices[{i}]", f"{path!r} is not a key of this protocol")
    return protocol


def _has_path(d: Any, dotted: str) -> bool:
    for part in dotted.split("."):
        if not isinstance(d, Mapping) or part not in d:
            return False
        d = d[part]
    return True


def _hyp_dict(h: Hypothesis) -> dict[str, Any]:
    return {
        "name": h.name, "statement": h.statement, "treatment": h.treatment, "control": h.control,
        "alternative": h.alternative, "alpha": h.alpha, "test": h.test, "interval": h.interval,
        "confidence": h.confidence,
    }  # fmt: skip


def _to_dict(p: Protocol) -> dict[str, Any]:
    c = p.conventions
    out: dict[str, Any] = {
        "identity": {
            "title": p.identity.title,
            "version": p.identity.version,
            "authors": list(p.identity.authors),
            "replicates": p.identity.replicates,
            "description": p.identity.description,
        },
        "hypotheses": {
            "primary": _hyp_dict(p.primary),
            "secondary": [_hyp_dict(h) for h in p.secondary],
        },
        "conventions": {k: getattr(c, k) for k in Conventions.__dataclass_fields__},
        "settings": {
            s.name: {
                "label": s.label,
                "description": s.description,
                "regularizers": list(s.regularizers),
                "weights": {k: s.weights[k] for k in WEIGHT_KEYS},
            }
            for s in p.settings
        },
        "conditions": {
            x.name: {
                "description": x.description,
                "acts_on": list(x.acts_on),
                "magnitudes": dict(x.magnitudes),
            }
            for x in p.conditions
        },
        "design": {
            "trials_per_cell": p.design.trials_per_cell,
            "training_runs_per_setting": p.design.training_runs_per_setting,
            "training_seeds": list(p.design.training_seeds),
            "demonstrations": p.design.demonstrations,
            "demos_sha256": p.design.demos_sha256,
            "observation": p.design.observation,
            "policy_preset": p.design.policy_preset,
        },
        "criteria": {
            "success": {
                "task_budget_s": p.criteria.task_budget_s,
                "seat_tolerance_m": p.criteria.seat_tolerance_m,
                "dwell_s": p.criteria.dwell_s,
            },
            "abort": {
                "force_limit_n": p.criteria.force_limit_n,
                "workspace_low": list(p.criteria.workspace_low),
                "workspace_high": list(p.criteria.workspace_high),
            },
        },
        "randomisation": {"scheme": p.randomisation.scheme, "seed": p.randomisation.seed},
        "blinding": {
            "enabled": p.blinding.enabled,
            "code_length": p.blinding.code_length,
            "description": p.blinding.description,
        },
        "stopping": {"rule": p.stopping.rule, "description": p.stopping.description},
        "exclusions": {
            "reasons": list(p.exclusions.reasons),
            "description": p.exclusions.description,
        },
        "interruption": {"rule": p.interruption.rule, "description": p.interruption.description},
        "analysis": {
            "secondary_adjustment": p.analysis.secondary_adjustment,
            "consistency_alpha": p.analysis.consistency_alpha,
            "original_counts": p.analysis.original_counts,
        },
        "provenance": {"our_choices": list(p.our_choices)},
    }
    if p.sample_size is not None:
        out["sample_size"] = {
            "p0": p.sample_size.p0,
            "p1": p.sample_size.p1,
            "target_power": p.sample_size.target_power,
            "rationale": p.sample_size.rationale,
        }
    return out


# ----------------------------------------------------------------------------- public API


def load_protocol(source: str | Path) -> Protocol:
    """Parse and validate a protocol from a path or from TOML text."""
    if isinstance(source, Path) or ("\n" not in source and source.endswith(".toml")):
        path = Path(source)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise MpregError(f"protocol file not found: {path}") from None
        except UnicodeDecodeError:
            raise MpregError(f"{path}: not UTF-8 text") from None
    else:
        text = source
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MpregError(f"protocol is not valid TOML: {exc}") from None
    return _parse(data)


def canonical_text(protocol: Protocol) -> str:
    """The normalised TOML text that is stored and hashed (defaults filled in, no comments)."""
    import tomli_w

    header = "# mpreg protocol, canonical form: the sha256 of this exact text locks it.\n"
    return header + tomli_w.dumps(protocol.to_dict(), multiline_strings=False)


def protocol_sha256(protocol_or_text: Protocol | str) -> str:
    """sha256 (hex) of a protocol's canonical text (or of a canonical text given as a str)."""
    text = (
        protocol_or_text if isinstance(protocol_or_text, str) else canonical_text(protocol_or_text)
    )
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class LockedProtocol:
    """A protocol as stored in the ledger: its row id, hash, lock time and parsed content."""

    id: int
    sha256: str
    locked_at: str
    text: str
    protocol: Protocol
    amends_id: int | None = None
    amendment_reason: str | None = None


def _locked(row: Mapping[str, Any]) -> LockedProtocol:
    return LockedProtocol(
        id=int(row["id"]),
        sha256=row["sha256"],
        locked_at=row["locked_at"],
        text=row["text"],
        protocol=load_protocol(row["text"] if "\n" in row["text"] else row["text"] + "\n"),
        amends_id=row.get("amends_id"),
        amendment_reason=row.get("amendment_reason"),
    )


def locked_protocol(ledger: Any, protocol_id: int | None = None) -> LockedProtocol:
    """The locked protocol with this id, or the one in force (the latest); errors if none."""
    rows = ledger.protocols()
    if not rows:
        raise MpregError("no protocol is locked in this ledger (run `mpreg replicate init`)")
    if protocol_id is None:
        return _locked(rows[-1])
    for r in rows:
        if int(r["id"]) == protocol_id:
            return _locked(r)
    raise MpregError(f"no locked protocol with id {protocol_id}")


def lock(
    ledger: Any,
    protocol: Protocol,
    amends_id: int | None = None,
    reason: str | None = None,
) -> LockedProtocol:
    """Lock a protocol in the ledger: the first one, or an amendment of the one in force.

    Refused: a second protocol without ``amends_id`` (an edited protocol is an amendment), an
    amendment without a reason, an amendment of a protocol that is not the one in force, and
    a text identical to one already locked.
    """
    text = canonical_text(protocol)
    sha = protocol_sha256(text)
    rows = ledger.protocols()
    for r in rows:
        if r["sha256"] == sha:
            raise MpregError(f"this protocol is already locked (id {r['id']}, sha256 {sha})")
    if amends_id is None:
        if reason:
            raise MpregError("--reason is for amendments: give --amends ID too")
        if rows:
            head = rows[-1]
            raise MpregError(
                f"protocol {head['id']} ({head['title']} v{head['version']}, "
                f"{head['sha256'][:12]}) is locked and cannot change; an edited protocol is an "
                f"amendment: pass --amends {head['id']} --reason TEXT"
            )
    else:
        if not rows:
            raise MpregError(f"--amends {amends_id}: no protocol is locked yet")
        if int(rows[-1]["id"]) != amends_id:
            ids = {int(r["id"]) for r in rows}
            if amends_id not in ids:
                raise MpregError(f"--amends {amends_id}: no locked protocol with that id")
            raise MpregError(
                f"--amends {amends_id}: protocol {rows[-1]['id']} is the one in force; "
                "amend that one"
            )
        if reason is None or not reason.strip():
            raise MpregError("an amendment needs a reason (--reason TEXT)")
    new_id = ledger.lock_protocol(
        text,
        sha,
        protocol.title,
        protocol.version,
        protocol.setting_names,
        protocol.condition_names,
        amends_id=amends_id,
        amendment_reason=reason.strip() if reason else None,
    )
    return locked_protocol(ledger, new_id)
