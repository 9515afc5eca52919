"""A locked protocol as an OSF-ready preregistration document (Markdown).

``export_markdown(locked)`` renders what the ledger locked — its id, the UTC lock time, the
sha256 and the canonical text itself — under the headings of OSF's Preregistration template
(study information, design plan, sampling plan, variables, analysis plan, other), ready to
paste into a registration or to upload as its file. The canonical text is embedded verbatim
in a fenced block, so a reader can recompute the hash from the document alone. The
protocol's ``[identity] registration`` (an OSF URL or DOI), when set, heads the document, and
`mpreg report` quotes it.
"""

from __future__ import annotations

import hashlib
import re
from typing import Any

from mpreg.ledger.protocol_lock import LockedProtocol
from mpreg.ledger.protocol_model import Design, Hypothesis, Protocol

FENCE_INFO = "toml"


def _fence(text: str) -> str:
    """A backtick fence longer than any run of backticks in ``text``."""
    runs = [len(m) for m in re.findall(r"`+", text)]
    return "`" * max(3, max(runs, default=0) + 1)


def _md(text: Any) -> str:
    """Table-cell text: one line, pipes escaped."""
    return " ".join(str(text).split()).replace("|", "\\|")


def _hypothesis(h: Hypothesis, role: str) -> str:
    return (
        f"- **{h.name}** ({role}): {h.statement.strip()} Treatment `{h.treatment}` vs control "
        f"`{h.control}`, alternative {h.alternative}, alpha {h.alpha:g}, test {h.test}, "
        f"{h.interval} interval at {h.confidence:.0%}."
    )


def canonical_block(markdown: str) -> str | None:
    """The canonical protocol text embedded in an exported document (None if absent): the
    lines between the ``toml`` fence that follows the "Canonical protocol text" heading."""
    m = re.search(r"## Canonical protocol text\n.*?\n(`{3,})toml\n(.*?\n)\1\n", markdown, re.S)
    return m.group(2) if m else None


def training_mode_text(design: Design) -> str:
    """How the locked runs are trained, in words: part of what the lock means (`train
    --locked` trains this mode; another one only as a recorded deviation)."""
    if design.mode == "ensemble":
        return (
            f"ensemble of up to {design.ensemble_size} runs (`design.training_mode = "
            f'"ensemble"`, `design.ensemble_size = {design.ensemble_size}`): runs that train the '
            "same loss terms are trained together as one batched computation, each keeping "
            "its own training seed, loss weights, data order and checkpoint, and registered as "
            "its own run; a member is close to, not bit-identical with, the solo training of "
            "its seed. Training in another mode is a deviation, recorded in each checkpoint "
            "it trains."
        )
    declared = (
        '`design.training_mode = "solo"`'
        if design.training_mode is not None
        else "not declared: `design.training_mode` absent means solo"
    )
    return (
        f"solo ({declared}): each run is trained on its own. Training in another mode (an "
        "ensemble) is a deviation, recorded in each checkpoint it trains."
    )


def export_markdown(locked: LockedProtocol) -> str:
    """The preregistration document of a locked protocol (see the module docstring)."""
    p: Protocol = locked.protocol
    text = locked.text if locked.text.endswith("\n") else locked.text + "\n"
    if hashlib.sha256(locked.text.encode("utf-8")).hexdigest() != locked.sha256:
        from mpreg.ledger.errors import LedgerError

        raise LedgerError(
            f"protocol {locked.id}: its stored text does not hash to its sha256 (run "
            "`mpreg ledger verify`); not exported"
        )
    ident = p.identity
    reg = ident.registration
    lines = [
        f"# Preregistration: {ident.title} (v{ident.version})",
        "",
        f"**Registration:** {reg}"
        if reg
        else (
            '**Registration:** not stated in the protocol (add `registration = "URL or DOI"` '
            "to its `[identity]` table before locking, or lock an amendment that adds it "
            "before any trial)"
        ),
        "",
        "| field | value |",
        "|---|---|",
        f"| protocol | {_md(ident.title)} v{_md(ident.version)} |",
        f"| locked in the ledger as | protocol {locked.id} |",
        f"| locked at (UTC) | {locked.locked_at} |",
        f"| sha256 of the canonical text | `{locked.sha256}` |",
    ]
    if locked.amends_id is not None:
        lines.append(
            f"| amends | protocol {locked.amends_id}: {_md(locked.amendment_reason or '')} |"
        )
    lines += [
        "",
        "The canonical text at the end of this document is exactly the text the ledger "
        "locked; its sha256 is the one above. Everything else here is rendered from it.",
        "",
        "## 1. Study information",
        "",
        f"**Title:** {ident.title}",
        "",
        f"**Authors:** {', '.join(ident.authors) or 'not stated'}",
        "",
        f"**Replicates:** {ident.replicates or 'not stated'}",
        "",
        f"**Description:** {ident.description.strip() or 'not stated'}",
        "",
        "**Hypotheses:**",
        "",
        _hypothesis(p.primary, "primary"),
        *(_hypothesis(h, "secondary") for h in p.secondary),
        "",
        "## 2. Design plan",
        "",
        "**Study type:** experiment: trials of trained policies under preregistered "
        "conditions, each trial logged to an append-only, hash-chained ledger.",
        "",
        f"**Blinding:** {'yes' if p.blinding.enabled else 'no'}: {p.blinding.description}",
        "",
        "**Study design:** every setting (arm) is trained "
        f"{p.design.training_runs_per_setting} time(s) and evaluated in every condition.",
        "",
        "| setting | label | regularizers | weights |",
        "|---|---|---|---|",
        *(
            f"| `{s.name}` | {_md(s.label)} | {_md(', '.join(s.regularizers) or 'none')} | "
            f"{_md(', '.join(f'{k} {v:g}' for k, v in s.weights.items()))} |"
            for s in p.settings
        ),
        "",
        "| condition | acts on | description |",
        "|---|---|---|",
        *(
            f"| `{c.name}` | {_md(', '.join(c.acts_on) or 'none')} | {_md(c.description)} |"
            for c in p.conditions
        ),
        "",
        f"**Randomisation:** {p.randomisation.scheme}, seed {p.randomisation.seed} (the "
        "schedule is a deterministic function of the protocol).",
        "",
        "## 3. Sampling plan",
        "",
        f"**Sample size:** {p.design.trials_per_cell} trials per setting and condition; "
        f"{p.design.training_runs_per_setting} training run(s) per setting (training seeds "
        f"{', '.join(str(x) for x in p.design.training_seeds)}); {p.design.demonstrations} "
        f"demonstrations (sha256 {p.design.demos_sha256}); {p.design.observation} observations; "
        f"policy preset `{p.design.policy_preset}`.",
        "",
        f"**Training mode:** {training_mode_text(p.design)}",
        "",
    ]
    if p.sample_size is not None:
        ss = p.sample_size
        lines += [
            f"**Sample size rationale:** planned for p0 {ss.p0:g} -> p1 {ss.p1:g} at target "
            f"power {ss.target_power:g}. {ss.rationale.strip()}",
            "",
        ]
    cr = p.criteria
    lines += [
        f"**Stopping rule:** {p.stopping.rule}: {p.stopping.description}",
        "",
        "## 4. Variables",
        "",
        "**Manipulated variables:** the setting (the regularizers in the training loss) and "
        "the condition (the perturbation of the evaluation cell).",
        "",
        f"**Measured variables:** task success: seated within {cr.seat_tolerance_m:g} m for "
        f"{cr.dwell_s:g} s within {cr.task_budget_s:g} s; a trial aborts (a failure) past "
        f"{cr.force_limit_n:g} N contact force or outside the workspace "
        f"{list(cr.workspace_low)} to {list(cr.workspace_high)} m. Executed-motion metrics "
        "are logged with each trial.",
        "",
        "## 5. Analysis plan",
        "",
        "**Statistical models and inference criteria:** the hypotheses above, each with its "
        f"test, interval and alpha; secondary hypotheses adjusted by "
        f"{p.analysis.secondary_adjustment}; consistency with the original study at alpha "
        f"{p.analysis.consistency_alpha:g}; unit of inference: {p.analysis.unit}"
        + (f", primary test {p.analysis.primary_test}" if p.analysis.primary_test else "")
        + ".",
        "",
        "**Data exclusion:** "
        + (
            f"only for the reasons {', '.join(p.exclusions.reasons)}"
            if p.exclusions.reasons
            else "none"
        )
        + (f": {p.exclusions.description}" if p.exclusions.description else "")
        + "; a correction is appended to the ledger, never an erasure.",
        "",
        f"**Missing data (interrupted trials):** rule `{p.interruption.rule}`"
        + (f": {p.interruption.description}" if p.interruption.description else "")
        + ".",
        "",
        "## 6. Other",
        "",
        "**Choices made where the original left them open:**",
        "",
        *(f"- `{c}`" for c in p.our_choices),
        *([] if p.our_choices else ["- none declared"]),
        "",
        "## Canonical protocol text",
        "",
        f"Save the lines between the fences (each ending in a newline) and `sha256sum` gives "
        f"`{locked.sha256}`.",
        "",
    ]
    fence = _fence(text)
    return "\n".join(lines) + f"\n{fence}{FENCE_INFO}\n{text}{fence}\n"
