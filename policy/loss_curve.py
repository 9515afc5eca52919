"""A training's loss curve from its checkpoint's ``loss_history`` (`mpreg checkpoint loss`).

The history is read with `checkpoint.read_checkpoint` (``weights_only``: a file that asks to
run code is refused before anything in it runs). Each entry is the mean of every loss term
over one logging window (``log_every`` iterations): ``loss`` (the weighted total), ``diff``
and the active terms (``bc``, ``jerk``, ``curvature``, ``generic``, ``eqv``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from mpreg.ledger.errors import MpregError

# term -> what the plot's legend calls it
TERM_LABELS = {
    "loss": "total (weighted)",
    "diff": "L_diff (denoising)",
    "bc": "L_BC",
    "jerk": "L_J (jerk prior)",
    "curvature": "L_C (curvature prior)",
    "generic": "L_G (generic smoothness)",
    "eqv": "L_eqv (SE(3) consistency)",
}


def loss_history(path: str | Path) -> tuple[dict[str, Any], list[dict[str, float]]]:
    """(what the checkpoint is, its loss history rows), refusing a file without a history."""
    from mpreg.policy.checkpoint import checkpoint_sha256, read_checkpoint

    ck = read_checkpoint(path)
    meta = ck.get("meta") or {}
    rows = meta.get("loss_history")
    if not isinstance(rows, list) or not rows:
        raise MpregError(f"checkpoint {path} has no loss history")
    for r in rows:
        if not isinstance(r, dict) or "iteration" not in r or "loss" not in r:
            raise MpregError(f"checkpoint {path}: its loss history is malformed")
    about = {
        "path": str(path),
        "sha256": checkpoint_sha256(path),
        "setting": meta.get("setting"),
        "training_seed": meta.get("training_seed"),
        "iterations": meta.get("iterations"),
        "demos_sha256": meta.get("demos_sha256"),
        "weights": meta.get("weights"),
    }
    return about, [{k: (int(v) if k == "iteration" else float(v)) for k, v in r.items()}
                   for r in rows]  # fmt: skip


def terms_of(rows: list[dict[str, float]]) -> list[str]:
    """The loss terms a history has, total first, in `TERM_LABELS` order then any others."""
    seen = {k for r in rows for k in r if k != "iteration"}
    return [k for k in TERM_LABELS if k in seen] + sorted(seen - TERM_LABELS.keys())


def plot_loss(about: dict[str, Any], rows: list[dict[str, float]], out: str | Path) -> Path:
    """Write the loss curve (PNG or SVG by suffix): every term against the iteration, log
    scale, titled with the setting, training seed, sha256 and window size; whole or not at all."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    if out.suffix.lower() not in (".png", ".svg", ".pdf"):
        raise MpregError(f"--out must end in .png, .svg or .pdf, not {out.name!r}")
    its = [r["iteration"] for r in rows]
    fig, ax = plt.subplots(figsize=(8.0, 4.2), dpi=120)
    for term in terms_of(rows):
        ys = [r.get(term, float("nan")) for r in rows]
        style = {"linewidth": 2.2, "color": "black"} if term == "loss" else {"linewidth": 1.2}
        ax.plot(its, ys, marker="o" if len(its) < 30 else None, markersize=3,
                label=TERM_LABELS.get(term, term), **style)  # fmt: skip
    window = its[0] if len(its) == 1 else its[1] - its[0]
    ax.set_yscale("log")
    ax.set_xlabel("training iteration")
    ax.set_ylabel(f"mean over each window of {window} iterations")
    ax.set_title(
        f"Training loss: setting {about['setting']}, training seed {about['training_seed']}, "
        f"{about['iterations']} iterations\ncheckpoint sha256 {about['sha256'][:12]}, "
        f"demonstrations {str(about['demos_sha256'])[:12]}",
        fontsize=9,
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, frameon=False, loc="upper left", bbox_to_anchor=(1.01, 1.0),
              title="terms before their weights", title_fontsize=8)  # fmt: skip
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.part{out.suffix}")
    try:
        fig.savefig(tmp)
    finally:
        plt.close(fig)
    os.replace(tmp, out)
    return out
