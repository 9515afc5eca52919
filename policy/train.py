"""Training: `train(cfg, demos_dir, out_dir, setting, seed, ...) -> TrainResult`.

* Deterministic under a seed on the CPU: the network is initialised after
  ``torch.manual_seed(seed)`` and every random draw of training (batch indices, timesteps,
  noise, crops, SE(3) transforms) comes from one ``torch.Generator`` seeded with ``seed``,
  whose state is saved with the training state.
* Periodic checkpoints: ``out_dir/last.pt`` (``policy.train_state.TrainingState``: model,
  EMA, optimiser, LR schedule, generator, loss history) every ``checkpoint_every``
  iterations, written atomically. A later call with
  the same run (setting, seed, weights, config, demonstrations) resumes from it; a different
  run in the same ``out_dir`` is refused.
* The result is ``out_dir/policy.pt`` (see `mpreg.policy.checkpoint`), optionally
  registered in the ledger.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpreg.ledger.errors import MpregError
from mpreg.policy.checkpoint import save_policy, software_version
from mpreg.policy.config import LossWeights, TrainConfig, check_setting, setting_weights
from mpreg.policy.data import (
    ACTION_MIN_HALF_RANGE,
    STATE_MIN_HALF_RANGE,
    DemoSet,
    MinMax,
    build_windows,
    check_demo_set,
    load_demo_set,
    state_indices,
    state_layout,
)
from mpreg.policy.frames import task_windows
from mpreg.policy.train_state import LAST, TrainingState

__all__ = ["LAST", "TrainResult", "TrainingState", "prepare", "register", "train"]
FINAL = "policy.pt"
KEPT = "kept"  # evaluable checkpoints along a training (``keep_every``)


@dataclass
class TrainResult:
    checkpoint: Path
    sha256: str
    iterations: int
    loss_history: list[dict[str, float]] = field(default_factory=list)
    resumed_from: int = 0  # iteration the run resumed at (0: fresh)
    seconds: float = 0.0  # wall time of this call's training loop
    meta: dict[str, Any] = field(default_factory=dict)


class _EMA:
    """EMA of the weights with Diffusion Policy's warm-up: decay = 1 − (1 + step)^−power."""

    def __init__(self, model: Any, power: float, max_decay: float) -> None:
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.power, self.max_decay, self.step = power, max_decay, 0

    def decay(self) -> float:
        return min(self.max_decay, max(0.0, 1.0 - (1.0 + self.step) ** -self.power))

    def update(self, model: Any) -> None:
        import torch

        d = self.decay()
        with torch.no_grad():
            for pe, p in zip(self.model.parameters(), model.parameters(), strict=True):
                pe.mul_(d).add_(p.detach(), alpha=1.0 - d)
            for be, b in zip(self.model.buffers(), model.buffers(), strict=True):
                be.copy_(b)
        self.step += 1


def _lr_lambda(warmup: int, total: int):
    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / max(1, warmup)
        progress = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))

    return f


def _as_demo_set(demos: Any) -> DemoSet:
    if hasattr(demos, "episodes") and hasattr(demos, "meta"):
        check_demo_set(demos)
        return demos
    return load_demo_set(demos)


@dataclass
class NetworkWindows:
    """A demonstration set's training windows as the network sees them (task frame applied)."""

    layout_full: Any  # StateLayout of the recorded state
    sel: list[int]  # the state entries the policy observes
    layout: Any  # StateLayout of those entries
    windows: Any  # policy.data.Windows (raw, base frame)
    obs: Any  # (N, To, S_sel) tensor
    action: Any  # (N, H, 11) tensor
    p0: Any  # (N, 3) tensor


def network_windows(ds: DemoSet, cfg: TrainConfig) -> NetworkWindows:
    """Every training window of ``ds`` for ``cfg``'s policy, converted to its task frame once."""
    import torch

    pcfg = cfg.policy
    meta_ds = dict(getattr(ds, "meta", {}) or {})
    s_dim = int(np.asarray(ds.episodes[0]["state"]).shape[1])
    layout_full = state_layout(meta_ds.get("state_names"), s_dim, cfg.reg.wrench_frame)
    sel = state_indices(layout_full, pcfg.obs_mode)
    layout = layout_full.select(sel)
    win = build_windows(ds, sel, layout_full.ee_pos, pcfg.obs_horizon, pcfg.pred_horizon)
    obs, act, p0 = task_windows(
        torch.from_numpy(win.obs),
        torch.from_numpy(win.action),
        torch.from_numpy(win.p0),
        layout,
        pcfg.task_frame,
    )
    return NetworkWindows(layout_full, sel, layout, win, obs, act, p0)


@dataclass
class Prepared:
    """What every training of one config on one demonstration set shares (computed once)."""

    ds: DemoSet
    meta_ds: dict[str, Any]
    demos_sha: str
    nw: NetworkWindows
    s_dim: int
    state_norm: MinMax
    action_norm: MinMax
    images: list[Any] | None

    @property
    def layout(self) -> Any:
        return self.nw.layout


def check_device(device: str) -> None:
    """Refuse a CUDA device on a machine without one (one line, before any work)."""
    import torch

    if device.startswith("cuda") and not torch.cuda.is_available():
        raise MpregError(f"device {device!r} requested but CUDA is not available")


def prepare(cfg: TrainConfig, demos_dir: str | Path | DemoSet) -> Prepared:
    """Check ``cfg`` and the demonstrations, and build the network's windows and norms."""
    import torch

    if cfg.num_threads > 0:
        torch.set_num_threads(cfg.num_threads)
    pcfg = cfg.policy
    if pcfg.pred_horizon % (2 ** (len(pcfg.down_dims) - 1)):
        raise MpregError("pred_horizon must be divisible by 2**(len(down_dims)-1)")
    check_device(cfg.device)
    ds = _as_demo_set(demos_dir)
    meta_ds = dict(getattr(ds, "meta", {}) or {})
    demos_sha = str(getattr(ds, "sha256", "") or "")
    nw = network_windows(ds, cfg)
    s_dim = int(np.asarray(ds.episodes[0]["state"]).shape[1])
    has_images = all(ep.get("image") is not None for ep in ds.episodes)
    if pcfg.obs_mode == "image" and not has_images:
        raise MpregError(
            "this preset uses image observations but the demonstrations have none "
            "(record them with image observations or use the 'cpu' preset)"
        )
    # the windows as the network sees them (task frame: converted once, not per batch)
    fit_obs, fit_act = nw.obs.numpy(), nw.action.numpy()
    state_norm = MinMax.fit(fit_obs.reshape(-1, fit_obs.shape[-1]), STATE_MIN_HALF_RANGE)
    action_norm = MinMax.fit(fit_act.reshape(-1, fit_act.shape[-1]), ACTION_MIN_HALF_RANGE)
    images = None
    if pcfg.obs_mode == "image":
        images = [torch.from_numpy(np.asarray(ep["image"], np.uint8)) for ep in ds.episodes]
    return Prepared(ds, meta_ds, demos_sha, nw, s_dim, state_norm, action_norm, images)


def run_key(prep: Prepared, cfg: TrainConfig, setting: str, seed: int, weights: LossWeights
            ) -> dict[str, Any]:  # fmt: skip
    """What identifies a training run in its ``last.pt`` (a resume must match it)."""
    return {
        "setting": setting,
        "seed": int(seed),
        "weights": weights.to_dict(),
        "config": cfg.to_dict(),
        "demos_sha256": prep.demos_sha,
    }


def run_meta(
    prep: Prepared,
    cfg: TrainConfig,
    setting: str,
    seed: int,
    weights: LossWeights,
    history: list[dict[str, float]],
) -> dict[str, Any]:
    """The meta a finished checkpoint carries (what trained it, and how to read its input)."""
    return {
        "setting": setting,
        "weights": weights.to_dict(),
        "training_seed": int(seed),
        "demos_sha256": prep.demos_sha,
        "iterations": int(cfg.iterations),
        "config": cfg.to_dict(),
        "preset": cfg.preset,
        "normalization": {"state": prep.state_norm.to_dict(), "action": prep.action_norm.to_dict()},
        "layout": prep.layout.to_dict(),
        "state_indices": prep.nw.sel,
        "state_dim": prep.s_dim,
        "state_names": list(prep.nw.layout_full.names),
        "obs_mode": cfg.policy.obs_mode,
        "action_names": list(prep.meta_ds.get("action_names") or []),
        "demos_policy_hz": prep.meta_ds.get("policy_hz"),
        "software_version": software_version(),
        "loss_history": history,
    }


def training_bar(label: str, total: int, start: int) -> tuple[Any, Any]:
    """The stderr progress bar of a training (solo or ensemble); plain lines when not a TTY."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from mpreg.runner.console_progress import progress_bar  # plain lines in a log

    bar = progress_bar(
        TextColumn(label),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[loss]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        transient=False,
    )
    task = bar.add_task("train", total=total, completed=start, loss="")
    bar.start()
    return bar, task


@dataclass
class _Solo:
    """A solo training's live objects; its ``TrainingState`` is taken from and put back in them."""

    model: Any
    ema: _EMA
    opt: Any
    sched: Any
    gen: Any

    @classmethod
    def build(cls, prep: Prepared, cfg: TrainConfig, seed: int) -> _Solo:
        """The network (initialised after ``torch.manual_seed(seed)``), EMA, AdamW, LR
        schedule and the run's generator, at iteration 0."""
        import torch

        from mpreg.policy.model import DiffusionPolicy

        torch.manual_seed(seed)
        model = DiffusionPolicy(cfg.policy, cfg.reg, prep.layout, prep.state_norm,
                                prep.action_norm).to(cfg.device)  # fmt: skip
        ema = _EMA(model, cfg.ema_power, cfg.ema_max_decay)
        opt = torch.optim.AdamW(
            model.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay
        )
        sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(cfg.warmup_steps, cfg.iterations))
        gen = torch.Generator().manual_seed(int(seed))
        return cls(model, ema, opt, sched, gen)

    def restore(self, st: TrainingState) -> None:
        """Continue from a saved state."""
        self.model.load_state_dict(st.model)
        self.ema.model.load_state_dict(st.ema)
        self.ema.step = st.ema_step
        self.opt.load_state_dict(st.optimizer)
        self.sched.load_state_dict(st.scheduler)
        self.gen.set_state(st.generator)

    def state(self, key: dict[str, Any], iteration: int, history: list) -> TrainingState:
        """The state to save at ``iteration``."""
        return TrainingState(key, iteration, self.model.state_dict(),
                             self.ema.model.state_dict(), self.ema.step, self.opt.state_dict(),
                             self.sched.state_dict(), self.gen.get_state(), history)  # fmt: skip

    def step(self, prep: Prepared, cfg: TrainConfig, weights: LossWeights) -> dict[str, float]:
        """One optimiser step on a batch drawn from the run's generator; the loss terms."""
        import torch

        loss, terms = self.model.compute_loss(draw_batch(prep, cfg, self.gen), weights, self.gen)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
        self.opt.step()
        self.sched.step()
        self.ema.update(self.model)
        terms["loss"] = float(loss.detach())
        return terms


def draw_batch(prep: Prepared, cfg: TrainConfig, gen: Any) -> Any:
    """A training batch: ``cfg.batch_size`` windows drawn with ``gen`` (and their frames)."""
    import torch

    from mpreg.policy.model import Batch

    win, images = prep.nw.windows, prep.images
    idx = torch.randint(0, len(win.obs), (cfg.batch_size,), generator=gen)
    img = None
    if images is not None:
        fi = win.frame_index[idx.numpy()]
        img = torch.stack([torch.stack([images[e][s] for e, s in row]) for row in fi])
    obs = prep.nw.obs[idx]
    if cfg.obs_noise_m > 0:
        obs = noisy_points(obs, prep.layout.groups, cfg.obs_noise_m, gen)
    return Batch(obs, prep.nw.action[idx], prep.nw.p0[idx], img,
                 bool(cfg.policy.task_frame))  # fmt: skip


def noisy_points(obs: Any, groups: list[tuple[str, list[int]]], std_m: float, gen: Any) -> Any:
    """``obs`` (B, To, S) with each ``point`` group offset by N(0, std_m²) per coordinate, one
    offset per window and point (shared by its To steps), drawn from ``gen``; a new tensor."""
    import torch

    out = obs.clone()
    for kind, ix in groups:
        if kind == "point":
            off = torch.randn(obs.shape[0], 1, len(ix), generator=gen, dtype=obs.dtype)
            out[..., ix] = obs[..., ix] + std_m * off
    return out


def resume_state(last: Path, key: dict[str, Any], out: Path, what: str) -> TrainingState | None:
    """The run's saved state in ``last`` (None: none yet); another run's is refused."""
    if not last.exists():
        return None
    st = TrainingState.read(last)
    if st.run_key != key:
        raise MpregError(
            f"{out} holds a checkpoint of a different training run ({what} differ); "
            "use another --out"
        )
    return st


class LossWindow:
    """The loss terms averaged over each logging window, appended to a run's history."""

    def __init__(self, history: list[dict[str, float]]) -> None:
        self.history, self.acc, self.n = history, {}, 0

    def add(self, terms: dict[str, float]) -> None:
        """Accumulate one step's terms."""
        for k, v in terms.items():
            self.acc[k] = self.acc.get(k, 0.0) + v
        self.n += 1

    def close(self, done: int) -> dict[str, float]:
        """End the window at iteration ``done``: its means, appended to the history."""
        rec = {"iteration": done, **{k: v / self.n for k, v in self.acc.items()}}
        self.history.append(rec)
        self.acc, self.n = {}, 0
        return rec


def train(
    cfg: TrainConfig,
    demos_dir: str | Path | DemoSet,
    out_dir: str | Path,
    setting: str,
    seed: int,
    weights: LossWeights | None = None,
    progress: bool = True,
    ledger_url: str | None = None,
    stop_after: int | None = None,
    deviations: list[str] | None = None,
    keep_every: int | None = None,
) -> TrainResult:
    """Train one policy. ``demos_dir`` may also be an in-memory demonstration set.

    ``weights`` defaults to `setting_weights(setting)`; a protocol passes its own.
    ``stop_after`` ends the call after that many total iterations, leaving ``last.pt`` as an
    interruption would (for tests of resuming); no final checkpoint is written then.
    ``deviations`` (a locked protocol trained otherwise than it says) go into the meta and
    the registered config; without them the meta has no such key.
    ``keep_every`` also keeps an evaluable checkpoint of the EMA weights every that many
    iterations, ``out_dir/kept/policy-itNNNNNNN.pt`` (its meta's ``iterations`` is where it
    was kept), for a cost-competence curve along one training (`bench/cost_competence.py`).
    """
    check_setting(setting)
    if weights is None:
        weights = setting_weights(setting)
    if not isinstance(weights, LossWeights):
        raise MpregError("weights must be a LossWeights")
    prep = prepare(cfg, demos_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    key = run_key(prep, cfg, setting, int(seed), weights)
    solo = _Solo.build(prep, cfg, seed)
    history: list[dict[str, float]] = []
    start = 0
    last = out / LAST
    st = resume_state(last, key, out, "setting/seed/weights/config/demos")
    if st is not None:
        solo.restore(st)
        history, start = st.history, st.iteration

    end = cfg.iterations if stop_after is None else min(cfg.iterations, stop_after)
    bar = task = None
    if progress:
        bar, task = training_bar(f"train {setting} seed {seed}", cfg.iterations, start)

    t0 = time.perf_counter()
    window = LossWindow(history)
    solo.model.train()
    try:
        for it in range(start, end):
            window.add(solo.step(prep, cfg, weights))
            done = it + 1
            if done % cfg.log_every == 0 or done == cfg.iterations:
                rec = window.close(done)
                if bar is not None:
                    bar.update(task, loss=f"loss {rec['loss']:.4f}")
            if bar is not None:
                bar.update(task, completed=done)
            if keep_every and done % keep_every == 0 and done < cfg.iterations:
                kept = run_meta(prep, cfg, setting, int(seed), weights, history)
                kept["iterations"], kept["kept_of"] = done, int(cfg.iterations)
                (out / KEPT).mkdir(exist_ok=True)
                save_policy(out / KEPT / f"policy-it{done:07d}.pt", solo.ema.model, kept)
            if done % cfg.checkpoint_every == 0 or done == end:
                solo.state(key, done, history).save(last)
    finally:
        if bar is not None:
            bar.stop()
    seconds = time.perf_counter() - t0

    meta = run_meta(prep, cfg, setting, int(seed), weights, history)
    if deviations:
        meta["deviations"] = list(deviations)
    if end < cfg.iterations:
        return TrainResult(last, "", end, history, start, seconds, meta)

    final = out / FINAL
    sha = save_policy(final, solo.ema.model, meta)
    result = TrainResult(final, sha, cfg.iterations, history, start, seconds, meta)
    if ledger_url:
        register(result, ledger_url)
    return result


def register(result: TrainResult, ledger_url: str) -> int:
    """Register a finished checkpoint in the ledger; returns the ledger's id."""
    from mpreg.ledger.store import Ledger

    m = result.meta
    config = m["config"]
    for key in ("training_mode", "deviations"):  # the ledger row says how it was trained
        if m.get(key):
            config = {**config, key: m[key]}
    with Ledger.open(ledger_url) as lg:
        return lg.register_checkpoint(
            sha256=result.sha256,
            setting=m["setting"],
            training_seed=m["training_seed"],
            demos_sha256=m["demos_sha256"] or None,
            weights=m["weights"],
            config=config,
            iterations=m["iterations"],
            path=str(Path(result.checkpoint).resolve()),
            software_version=m["software_version"],
        )
