"""Canonical names shared by every room: settings, conditions, runners and metrics."""

from __future__ import annotations

# Table I of the seed paper, in its order; keys are canonical setting names.
SETTINGS: dict[str, str] = {
    "full": "Full",
    "jerk_only": "Jerk only",
    "curvature_only": "Speed-curvature only",
    "neither": "Neither",
    "generic": "Generic smoothness",
}

# The 2 x 2 component comparison: setting -> (minimum jerk on, speed-curvature on).
FACTORIAL: dict[str, tuple[bool, bool]] = {
    "full": (True, True),
    "jerk_only": (True, False),
    "curvature_only": (False, True),
    "neither": (False, False),
}

CONDITIONS: tuple[str, ...] = ("seen", "geometry", "pose", "lighting")

# "rehearsal": the real-robot path run against the AUBO simulator (runner.sim_aubo); never
# robot data, and never part of a protocol's analysis (analysis.conformance).
REHEARSAL = "rehearsal"
RUNNERS: tuple[str, ...] = ("sim", "real", "import", REHEARSAL)

# The abort reason of a trial logged under the protocol's interruption rule "record" (its
# rollout started and never ended; `runner.session` writes it, `replicate check` reads it).
INTERRUPTED = "interrupted"

# Executed-motion metrics stored with each trial (all nullable), with units.
METRICS: dict[str, str] = {
    "executed_jerk_rms": "m/s^3, RMS jerk of the executed end-effector path",
    "log_dimensionless_jerk": "log dimensionless jerk (more negative is smoother)",
    "sc_exponent": "fitted speed-curvature exponent (two-thirds law: -1/3)",
    "sc_r2": "R^2 of the speed-curvature log-log fit",
    "peak_contact_force": "N, peak wrist force during insertion",
    "mean_contact_force": "N, mean wrist force during insertion",
    "duration_s": "s, time to completion or termination",
    "path_length": "m, executed end-effector path length",
}

# Phase reached is a categorical metric stored as text.
PHASES: tuple[str, ...] = ("start", "grasp", "unplug", "transfer", "insert", "done")


def setting_label(name: str) -> str:
    """Display label of a setting (Table I wording for canonical names)."""
    return SETTINGS.get(name, name)


def order_settings(names: list[str]) -> list[str]:
    """Canonical settings first in Table I order, then others in first-seen order."""
    canon = [s for s in SETTINGS if s in names]
    rest = [s for s in dict.fromkeys(names) if s not in SETTINGS]
    return canon + rest
