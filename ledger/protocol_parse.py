"""Parsing a protocol: TOML text or file -> a validated ``Protocol``.

Every error is an ``MpregError`` that names the offending key
(``settings.full.weights.jerk: must be a number >= 0``); a key the schema does not know is an
error too. Omitted optional keys take the defaults of the dataclasses in ``protocol_model``.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mpreg.ledger.errors import MpregError
from mpreg.ledger.protocol_model import (
    ACTS_ON,
    ADJUSTMENTS,
    ALTERNATIVES,
    ANALYSIS_UNITS,
    ANY_DEMOS,
    DEFAULT_ACTS_ON,
    INTERRUPTION_RULES,
    INTERVALS,
    OBSERVATIONS,
    REGULARIZERS,
    RUN_TESTS,
    STOPPING_RULES,
    TESTS,
    WEIGHT_KEYS,
    Analysis,
    Blinding,
    Condition,
    Conventions,
    Criteria,
    Design,
    Exclusions,
    Hypothesis,
    Identity,
    Interruption,
    Protocol,
    Randomisation,
    SampleSize,
    Setting,
    Stopping,
)
from mpreg.ledger.protocol_table import _err, _Table
from mpreg.ledger.schema import SEED_MAX

_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_NAME = re.compile(r"^[a-z][a-z0-9_]{0,63}$")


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


def _identity(root: _Table) -> Identity:
    """The ``[identity]`` table."""
    ident_t = root.table("identity")
    identity = Identity(
        title=ident_t.text("title"),
        version=ident_t.text("version"),
        authors=ident_t.strs("authors", []),
        replicates=ident_t.str("replicates", ""),
        description=ident_t.str("description", ""),
        registration=_registration(ident_t),
    )
    ident_t.done()
    return identity


def _registration(ident_t: _Table) -> str | None:
    """``identity.registration``: where the protocol is publicly registered, an https URL
    (e.g. https://osf.io/abcde) or a DOI (10.NNNN/...; doi: and https://doi.org/ forms too)."""
    import re

    if not ident_t.has("registration"):
        return None
    v = ident_t.str("registration").strip()
    url = re.fullmatch(r"https://[^\s/]+\.[^\s/]+(/\S*)?", v)
    doi = re.fullmatch(r"(doi:|https://doi\.org/)?10\.\d{4,9}/\S+", v, re.IGNORECASE)
    if not (url or doi):
        raise _err(
            ident_t.key("registration"),
            f"must be an https URL or a DOI (10.NNNN/...), got {v!r}",
        )
    return v


def _settings(root: _Table) -> tuple[Setting, ...]:
    """The ``[settings.*]`` tables: weights, the regularizers they switch on, shared terms."""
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
    return tuple(settings)


def _hypotheses(root: _Table, names: tuple[str, ...]) -> tuple[Hypothesis, tuple[Hypothesis, ...]]:
    """The primary hypothesis (default: jerk_only > neither) and the secondary ones."""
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
    return primary, secondary


def _conventions(root: _Table) -> Conventions:
    """The ``[conventions]`` table (defaults: ``Conventions()``)."""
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
    return conventions


def _conditions(root: _Table) -> tuple[Condition, ...]:
    """The ``[conditions.*]`` tables: what each perturbs and its magnitudes."""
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
    return tuple(conditions)


# Bounds on a design, checked when a protocol is parsed (so before it can be locked): the
# schedule is built in memory and stored in one transaction, and slot ids and trial seeds are
# 32-bit; a design past these would run for minutes and then fail (or never finish).
SCHEDULE_SLOTS_MAX = 1_000_000
TRAINING_RUNS_MAX = 10_000
DEMONSTRATIONS_MAX = 1_000_000
TRAINING_MODES = ("solo", "ensemble")


def _design(root: _Table) -> Design:
    """The ``[design]`` table: sample size per cell, training runs and seeds, demonstrations."""
    des_t = root.table("design")
    runs = des_t.int("training_runs_per_setting", minimum=1, maximum=TRAINING_RUNS_MAX)
    seeds = des_t.raw("training_seeds", list(range(runs)))
    if (
        not isinstance(seeds, list)
        or not all(isinstance(x, int) and not isinstance(x, bool) for x in seeds)
        or not all(0 <= x <= SEED_MAX for x in seeds)
        or len(seeds) != runs
        or len(set(seeds)) != len(seeds)
    ):
        raise _err(
            des_t.key("training_seeds"),
            f"must be {runs} distinct integers in 0..{SEED_MAX} (one per independent training run)",
        )
    demos_hash = des_t.str("demos_sha256", ANY_DEMOS).strip().lower() or ANY_DEMOS
    if demos_hash != ANY_DEMOS and not _HEX64.match(demos_hash):
        raise _err(des_t.key("demos_sha256"), 'must be 64 hex digits or "any"')
    # optional (absent: solo, and absent from the canonical text as before it existed)
    has_mode = des_t.has("training_mode")
    mode = des_t.str("training_mode", choices=TRAINING_MODES) if has_mode else None
    size = (
        des_t.int("ensemble_size", minimum=2, maximum=TRAINING_RUNS_MAX)
        if des_t.has("ensemble_size")
        else None
    )
    if mode == "ensemble" and size is None:
        raise _err(des_t.key("ensemble_size"), 'missing (required with training_mode = "ensemble")')
    if size is not None and mode != "ensemble":
        raise _err(des_t.key("ensemble_size"), 'only applies with training_mode = "ensemble"')
    design = Design(
        trials_per_cell=des_t.int("trials_per_cell", minimum=1, maximum=SCHEDULE_SLOTS_MAX),
        training_runs_per_setting=runs,
        training_seeds=tuple(seeds),
        demonstrations=des_t.int("demonstrations", minimum=1, maximum=DEMONSTRATIONS_MAX),
        demos_sha256=demos_hash,
        observation=des_t.str("observation", choices=OBSERVATIONS),
        policy_preset=des_t.str("policy_preset"),
        training_mode=mode,
        ensemble_size=size,
    )
    des_t.done()
    return design


def _criteria(root: _Table) -> Criteria:
    """The ``[criteria.success]`` and ``[criteria.abort]`` tables."""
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
    return criteria


def _randomisation(root: _Table) -> Randomisation:
    """The ``[randomisation]`` table."""
    rnd_t = root.table("randomisation")
    randomisation = Randomisation(
        seed=rnd_t.int("seed", minimum=0), scheme=rnd_t.str("scheme", "blocked", ("blocked",))
    )
    rnd_t.done()
    return randomisation


def _blinding(root: _Table) -> Blinding:
    """The optional ``[blinding]`` table."""
    bl_t = root.table("blinding", required=False)
    db = Blinding()
    blinding = Blinding(
        enabled=bl_t.bool("enabled", db.enabled),
        code_length=bl_t.int("code_length", db.code_length, minimum=3),
        description=bl_t.str("description", db.description),
    )
    bl_t.done()
    return blinding


def _stopping(root: _Table) -> Stopping:
    """The optional ``[stopping]`` table."""
    sp_t = root.table("stopping", required=False)
    ds = Stopping()
    stopping = Stopping(
        rule=sp_t.str("rule", ds.rule, STOPPING_RULES),
        description=sp_t.str("description", ds.description),
    )
    sp_t.done()
    return stopping


def _exclusions(root: _Table) -> Exclusions:
    """The optional ``[exclusions]`` table."""
    ex_t = root.table("exclusions", required=False)
    exclusions = Exclusions(
        reasons=ex_t.strs("reasons", []), description=ex_t.str("description", "")
    )
    ex_t.done()
    return exclusions


def _interruption(root: _Table) -> Interruption:
    """The optional ``[interruption]`` table."""
    in_t = root.table("interruption", required=False)
    interruption = Interruption(
        rule=in_t.str("rule", "rerun", INTERRUPTION_RULES),
        description=in_t.str("description", ""),
    )
    in_t.done()
    return interruption


def _sample_size(root: _Table) -> SampleSize | None:
    """The optional ``[sample_size]`` table (None when absent)."""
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
    return sample_size


def _analysis(root: _Table) -> Analysis:
    """The optional ``[analysis]`` table."""
    an_t = root.table("analysis", required=False)
    da = Analysis()
    analysis = Analysis(
        secondary_adjustment=an_t.str("secondary_adjustment", da.secondary_adjustment, ADJUSTMENTS),
        consistency_alpha=an_t.num(
            "consistency_alpha", da.consistency_alpha, positive=True, below=0.5
        ),
        original_counts=an_t.str("original_counts", da.original_counts),
        unit=an_t.str("unit", da.unit, ANALYSIS_UNITS),
        primary_test=an_t.str("primary_test", "", RUN_TESTS) if an_t.has("primary_test") else "",
        equivalence_margin=(
            an_t.num("equivalence_margin", positive=True, below=1.0)
            if an_t.has("equivalence_margin")
            else None
        ),
        original_effect=(
            an_t.num("original_effect", minimum=-1.0, below=1.0)
            if an_t.has("original_effect")
            else None
        ),
    )
    if analysis.primary_test and analysis.unit != "run":
        raise _err(an_t.key("primary_test"), 'is a run-level test: needs unit = "run"')
    an_t.done()
    return analysis


def _our_choices(root: _Table) -> tuple[str, ...]:
    """``provenance.our_choices``: the keys that are our choices, not the paper's."""
    prov_t = root.table("provenance", required=False)
    our_choices = prov_t.strs("our_choices", [])
    prov_t.done()
    return our_choices


def _parse(data: Mapping[str, Any]) -> Protocol:
    """A validated Protocol from TOML data; tables are read in this order, so the first error
    reported is the same whatever the order of the file."""
    root = _Table(data, "")
    identity = _identity(root)
    settings = _settings(root)  # first: hypotheses refer to them
    names = tuple(s.name for s in settings)
    primary, secondary = _hypotheses(root, names)
    conventions = _conventions(root)
    conditions = _conditions(root)
    design = _design(root)
    total = len(settings) * len(conditions) * design.trials_per_cell
    if total > SCHEDULE_SLOTS_MAX:
        raise _err(
            "design.trials_per_cell",
            f"gives {total} slots ({len(settings)} settings x {len(conditions)} conditions x "
            f"{design.trials_per_cell}); a schedule holds at most {SCHEDULE_SLOTS_MAX}",
        )
    criteria = _criteria(root)
    randomisation = _randomisation(root)
    blinding = _blinding(root)
    stopping = _stopping(root)
    exclusions = _exclusions(root)
    interruption = _interruption(root)
    sample_size = _sample_size(root)
    analysis = _analysis(root)
    our_choices = _our_choices(root)
    root.done()

    protocol = Protocol(
        identity=identity,
        primary=primary,
        secondary=secondary,
        conventions=conventions,
        settings=settings,
        conditions=conditions,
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
