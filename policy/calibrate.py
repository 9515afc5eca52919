"""Weight calibration on a pilot checkpoint: the protocols' rule "each prior's weighted term is
about a fraction f of L_diff at the end of a pilot `neither` run".

`pilot_terms` measures L_diff, L_J and L_C of a trained (state-mode) checkpoint on its own
demonstrations, averaged over random batches of training windows, each term weighted by the
noise level as in the loss (`DiffusionPolicy.compute_loss`); `rule_weights` turns them into
λ_J = f·L_diff/L_J and λ_C = f·L_diff/L_C. The generic control is strength-matched to the jerk
prior by construction (λ_G = λ_J, see `LossWeights`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from mpreg.ledger.errors import MpregError

if TYPE_CHECKING:
    from mpreg.policy.data import DemoSet


@dataclass(frozen=True)
class PilotTerms:
    """Mean loss terms of a pilot checkpoint over ``batches`` batches of ``batch_size``."""

    diff: float
    jerk: float
    curvature: float
    batches: int
    batch_size: int
    checkpoint_sha256: str
    demos_sha256: str


def pilot_terms(
    checkpoint: str | Path,
    demos_dir: str | Path | DemoSet,
    batches: int = 50,
    batch_size: int = 256,
    seed: int = 0,
) -> PilotTerms:
    """L_diff, L_J and L_C of ``checkpoint``'s (EMA) network on its demonstrations.

    ``demos_dir`` is a recorded directory or an in-memory set; it must be the set the
    checkpoint was trained on (their sha256 is checked). Batches, timesteps and noise come
    from one generator seeded with ``seed``.
    """
    import torch

    from mpreg.policy.checkpoint import build_model, checkpoint_sha256, read_checkpoint
    from mpreg.policy.config import LossWeights, TrainConfig
    from mpreg.policy.model import Batch
    from mpreg.policy.train import _as_demo_set, network_windows

    if batches < 1 or batch_size < 1:
        raise MpregError("batches and batch_size must be >= 1")
    ck = read_checkpoint(checkpoint)
    meta = ck["meta"]
    if meta.get("obs_mode") != "state":
        raise MpregError("pilot_terms measures state-mode checkpoints only")
    ds = _as_demo_set(demos_dir)
    if meta.get("demos_sha256") and ds.sha256 != meta["demos_sha256"]:
        raise MpregError(
            f"these demonstrations are not the set {checkpoint} was trained on "
            f"(sha256 {ds.sha256[:12]}... vs {str(meta['demos_sha256'])[:12]}...)"
        )
    cfg = TrainConfig.from_dict(meta["config"])
    model = build_model(meta)
    model.load_state_dict(ck["state_dict"])
    model.eval()
    nw = network_windows(ds, cfg)
    obs, act, p0 = nw.obs, nw.action, nw.p0
    probe = LossWeights(jerk=1.0, curvature=1.0)  # computes both terms; weights unused here
    gen = torch.Generator().manual_seed(int(seed))
    sums = {"diff": 0.0, "jerk": 0.0, "curvature": 0.0}
    with torch.no_grad():
        for _ in range(batches):
            idx = torch.randint(0, len(obs), (batch_size,), generator=gen)
            batch = Batch(obs[idx], act[idx], p0[idx], None, bool(cfg.policy.task_frame))
            _, terms = model.compute_loss(batch, probe, gen)
            for k in sums:
                sums[k] += terms[k]
    return PilotTerms(
        diff=sums["diff"] / batches,
        jerk=sums["jerk"] / batches,
        curvature=sums["curvature"] / batches,
        batches=batches,
        batch_size=batch_size,
        checkpoint_sha256=checkpoint_sha256(checkpoint),
        demos_sha256=ds.sha256,
    )


def rule_weights(terms: list[PilotTerms], fraction: float = 0.15) -> dict[str, float]:
    """λ_J and λ_C by the rule, from the mean terms over one or more pilot checkpoints."""
    if not terms:
        raise MpregError("rule_weights needs at least one pilot")
    if not 0 < fraction < 1:
        raise MpregError("fraction must be in (0, 1)")
    n = len(terms)
    diff = sum(t.diff for t in terms) / n
    jerk = sum(t.jerk for t in terms) / n
    curv = sum(t.curvature for t in terms) / n
    if jerk <= 0 or curv <= 0:
        raise MpregError("a pilot's L_J or L_C is zero: the rule cannot scale it")
    lam_j = fraction * diff / jerk
    return {
        "diff": diff,
        "jerk_term": jerk,
        "curvature_term": curv,
        "jerk": lam_j,
        "curvature": fraction * diff / curv,
        "generic": lam_j,
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m mpreg.policy.calibrate DEMOS CKPT [CKPT ...]``: print the terms as JSON."""
    import argparse
    import json
    import sys
    from dataclasses import asdict

    ap = argparse.ArgumentParser(prog="python -m mpreg.policy.calibrate", description=__doc__)
    ap.add_argument("demos", type=Path)
    ap.add_argument("checkpoints", type=Path, nargs="+")
    ap.add_argument("--batches", type=int, default=50)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--fraction", type=float, default=0.15)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    try:
        pilots = [pilot_terms(c, a.demos, a.batches, a.batch_size, a.seed) for c in a.checkpoints]
        out = {
            "pilots": [
                {"checkpoint": str(c), **asdict(p)}
                for c, p in zip(a.checkpoints, pilots, strict=True)
            ],
            "fraction": a.fraction,
            "rule": rule_weights(pilots, a.fraction),
        }
    except MpregError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    sys.stdout.write(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
