"""Ensemble training: K runs of one architecture trained together as one batched computation.

Each member is a training run of its own, exactly as `policy.train.train` would run it, and
keeps everything a solo run keeps:

* its initialisation (``torch.manual_seed(seed)`` before the network is built) and its own
  ``torch.Generator`` seeded with its seed, from which its batch indices, crops, timesteps,
  noise and SE(3) transforms are drawn in the solo order (`DiffusionPolicy.loss_inputs`);
  the network has no dropout, so that is every random stream of a step;
* its loss weights (values may differ between members; the set of active terms must be
  the same, since the batched loss computes one set of terms), its gradient clipping (per
  member norm), AdamW state, LR schedule, EMA and loss history;
* its ``out_dir/last.pt`` in the solo format (written every ``checkpoint_every``
  iterations), its ``out_dir/policy.pt``, and its ledger registration.

The members' parameters are stacked (``torch.func.stack_module_state``) and one step is
``torch.func.vmap`` over ``functional_call`` of the deterministic loss
(`DiffusionPolicy.loss_terms`); the sum of the members' losses is back-propagated once
(members share no parameter, so each member's gradient is its own loss's), and one AdamW over
the stacked tensors is elementwise the members' own AdamWs. The same code runs on ``cuda``
(members batched on one GPU) and on the CPU, where the tests run it.

What differs from a solo run: floating-point order inside batched kernels (a member's
weights are close to, not bit-identical with, the solo run of its seed), and the mode is
recorded: ``meta["training_mode"] = {"kind": "ensemble", "size": K, "member": i}`` in the
checkpoint, in the registered checkpoint's config, and in the ``last.pt`` run key (so a solo
call refuses to resume an ensemble member's state, and the other way round).

Resuming: every member resumes from its own ``last.pt``; members found at different
iterations (an interruption between two members' writes) are brought level first, the ones
behind training as a smaller ensemble up to the others' iteration.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from mpreg.ledger.errors import MpregError
from mpreg.policy.checkpoint import save_policy
from mpreg.policy.config import LossWeights, TrainConfig, check_setting, setting_weights
from mpreg.policy.data import DemoSet
from mpreg.policy.train import (
    FINAL,
    LAST,
    LossWindow,
    Prepared,
    TrainResult,
    _lr_lambda,
    draw_batch,
    prepare,
    register,
    resume_state,
    run_key,
    run_meta,
    training_bar,
)
from mpreg.policy.train_state import TrainingState


@dataclass(frozen=True)
class Member:
    """One run of an ensemble: its setting, training seed, loss weights and output folder."""

    setting: str
    seed: int
    out_dir: Path
    weights: LossWeights | None = None

    def resolved_weights(self) -> LossWeights:
        """The member's weights (the setting's defaults when none were given)."""
        return self.weights if self.weights is not None else setting_weights(self.setting)


def training_mode(size: int, member: int) -> dict[str, Any]:
    """How a member was trained, as its checkpoint and ledger row record it."""
    return {"kind": "ensemble", "size": int(size), "member": int(member)}


def check_members(members: Sequence[Member]) -> list[LossWeights]:
    """Refuse an ensemble that cannot be one batched computation; returns the weights."""
    if not members:
        raise MpregError("an ensemble needs at least one member")
    outs = [Path(m.out_dir).resolve() for m in members]
    if len(set(outs)) != len(outs):
        raise MpregError("every ensemble member needs its own output directory")
    weights = []
    for m in members:
        check_setting(m.setting)
        w = m.resolved_weights()
        if not isinstance(w, LossWeights):
            raise MpregError("weights must be a LossWeights")
        weights.append(w)
    active = {w.active() for w in weights}
    if len(active) > 1:
        raise MpregError(
            "ensemble members must train the same loss terms (weights may differ in value): "
            + "; ".join(
                f"{m.setting} seed {m.seed}: {', '.join(w.active()) or 'L_diff only'}"
                for m, w in zip(members, weights, strict=True)
            )  # fmt: skip
        )
    return weights


def train_ensemble(
    cfg: TrainConfig,
    demos_dir: str | Path | DemoSet,
    members: Sequence[Member],
    progress: bool = True,
    ledger_url: str | None = None,
    stop_after: int | None = None,
    deviations: list[str] | None = None,
) -> list[TrainResult]:
    """Train ``members`` together (one vmapped step for all), each as its own run.

    Returns one `TrainResult` per member, in order; with ``ledger_url`` each finished member
    is registered exactly as `policy.train.train` registers a solo run. ``stop_after`` ends
    the call at that total iteration, leaving every member's ``last.pt`` (tests of resuming).
    """

    from mpreg.policy.model import DiffusionPolicy

    weights = check_members(members)
    prep = prepare(cfg, demos_dir)
    k = len(members)
    states: list[TrainingState] = []
    for i, (m, w) in enumerate(zip(members, weights, strict=True)):
        key = {**run_key(prep, cfg, m.setting, m.seed, w), "mode": training_mode(k, i)}
        out = Path(m.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        st = resume_state(out / LAST, key, out,
                          "setting/seed/weights/config/demos or training mode")  # fmt: skip
        states.append(st or _fresh_state(prep, cfg, m.seed, key, DiffusionPolicy))
    starts = [s.iteration for s in states]
    end = cfg.iterations if stop_after is None else min(cfg.iterations, stop_after)
    t0 = time.perf_counter()
    # bring members level (an interruption between two members' writes), then run together
    while True:
        lo = min(s.iteration for s in states)
        if lo >= end:
            break
        ahead = sorted({s.iteration for s in states if s.iteration > lo})
        stop = min(ahead[0], end) if ahead else end
        group = [i for i, s in enumerate(states) if s.iteration == lo]
        _run(prep, cfg, [members[i] for i in group], [weights[i] for i in group],
             [states[i] for i in group], lo, stop, progress)  # fmt: skip
    seconds = time.perf_counter() - t0

    results = []
    for i, (m, w, st) in enumerate(zip(members, weights, states, strict=True)):
        meta = run_meta(prep, cfg, m.setting, m.seed, w, st.history)
        meta["training_mode"] = training_mode(k, i)
        if deviations:
            meta["deviations"] = list(deviations)
        out = Path(m.out_dir)
        if end < cfg.iterations:
            results.append(TrainResult(out / LAST, "", end, st.history, starts[i], seconds, meta))
            continue
        model = _module(prep, cfg, DiffusionPolicy)
        model.load_state_dict(st.ema)
        sha = save_policy(out / FINAL, model, meta)
        res = TrainResult(out / FINAL, sha, cfg.iterations, st.history, starts[i], seconds, meta)
        if ledger_url:
            register(res, ledger_url)
        results.append(res)
    return results


def _module(prep: Prepared, cfg: TrainConfig, cls: Any) -> Any:
    """A fresh network of ``cfg`` on its device (its weights are then loaded or stacked)."""
    return cls(cfg.policy, cfg.reg, prep.layout, prep.state_norm, prep.action_norm).to(cfg.device)


def _fresh_state(prep: Prepared, cfg: TrainConfig, seed: int, key: dict[str, Any], cls: Any
                 ) -> TrainingState:  # fmt: skip
    """A member's state at iteration 0: exactly the solo run's initialisation."""
    import torch

    torch.manual_seed(seed)
    model = _module(prep, cfg, cls)
    opt = torch.optim.AdamW(
        model.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay
    )
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(cfg.warmup_steps, cfg.iterations))
    gen = torch.Generator().manual_seed(int(seed))
    sd = {n: v.detach().clone() for n, v in model.state_dict().items()}
    return TrainingState(key, 0, sd, {n: v.clone() for n, v in sd.items()}, 0, opt.state_dict(),
                         sched.state_dict(), gen.get_state(), [])  # fmt: skip


def _loss_module(model: Any) -> Any:
    """The network's deterministic loss as a module's ``forward`` (``functional_call`` calls it)."""
    from torch import nn

    class LossModule(nn.Module):
        def __init__(self, m: Any) -> None:
            super().__init__()
            self.m = m

        def forward(self, x: Any, active: tuple[str, ...], scale: dict[str, Any]) -> Any:
            return self.m.loss_terms(x, active, scale)

    return LossModule(model)


@dataclass
class _Stacked:
    """The live training objects of members at one iteration, stacked for one vmapped step."""

    base: Any  # a network of the architecture (its buffers are every member's)
    params: dict[str, Any]  # name -> (K, ...) leaf tensor requiring grad
    names: list[str]
    ema: dict[str, Any]  # name -> (K, ...) EMA weights
    ema_buffers: dict[str, Any]
    opt: Any  # one AdamW over the stacked tensors (elementwise the members' own)
    sched: Any
    gens: list[Any]  # each member's generator
    decay: SimpleNamespace  # the solo EMA's warm-up rule (`_EMA.decay` reads these fields)

    def to_states(self, states: list[TrainingState], done: int) -> None:
        """Each member's slice, at iteration ``done``, into its state (solo layout)."""
        base, names, params, ema = self.base, self.names, self.params, self.ema
        for i, st in enumerate(states):
            st.iteration = done
            st.model = _member_dict(base, {n: params[n][i] for n in names})
            mine = {n: ema[n][i].detach().clone() for n in names}
            st.ema = {n: mine[n] if n in mine else self.ema_buffers[n] for n in base.state_dict()}
            st.ema_step = self.decay.step
            st.optimizer = _member_optimizer(self.opt.state_dict(), i)
            st.scheduler = self.sched.state_dict()
            st.generator = self.gens[i].get_state()


def _stack(prep: Prepared, cfg: TrainConfig, states: list[TrainingState]) -> _Stacked:
    """The members' states as stacked parameters, EMA, optimiser, schedule and generators."""
    import torch
    from torch.func import stack_module_state

    from mpreg.policy.model import DiffusionPolicy

    device = cfg.device
    models = []
    for st in states:
        m = _module(prep, cfg, DiffusionPolicy)
        m.load_state_dict(st.model)
        models.append(m)
    base = models[0]
    params, _ = stack_module_state(models)  # leaf tensors (K, ...), requiring grad
    names = list(params)
    ema = {n: torch.stack([st.ema[n] for st in states]).to(device) for n in names}
    ema_buffers = {n: states[0].ema[n] for n, _ in base.named_buffers() if n in states[0].ema}
    opt = torch.optim.AdamW(
        [params[n] for n in names], lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay
    )
    # the solo order: scheduler built, then both states loaded (the group's lr comes back)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(cfg.warmup_steps, cfg.iterations))
    opt.load_state_dict(_stack_optimizer([st.optimizer for st in states], device))
    sched.load_state_dict(states[0].scheduler)
    gens = []
    for st in states:
        g = torch.Generator()
        g.set_state(st.generator)
        gens.append(g)
    decay = SimpleNamespace(power=cfg.ema_power, max_decay=cfg.ema_max_decay,
                            step=states[0].ema_step)  # fmt: skip
    return _Stacked(base, params, names, ema, ema_buffers, opt, sched, gens, decay)


def _batched_loss(stk: _Stacked, active: tuple[str, ...]) -> tuple[Any, list[str]]:
    """The members' deterministic losses as one vmapped function, and the input fields."""
    from torch.func import functional_call, vmap

    from mpreg.policy.model import LossInputs

    buffers = {"m." + n: b for n, b in stk.base.named_buffers()}  # the same for every member
    wrapper = _loss_module(stk.base)
    fields = [f.name for f in dataclasses.fields(LossInputs)]

    def member_loss(p: dict[str, Any], x: dict[str, Any], sc: dict[str, Any]) -> Any:
        full = {"m." + n: v for n, v in p.items()}
        inputs = LossInputs(**{f: x.get(f) for f in fields})
        return functional_call(wrapper, (full, buffers), (inputs, active, sc))

    return vmap(member_loss, in_dims=(0, 0, 0)), fields


def _run(
    prep: Prepared,
    cfg: TrainConfig,
    members: Sequence[Member],
    weights: Sequence[LossWeights],
    states: list[TrainingState],
    start: int,
    end: int,
    progress: bool,
) -> None:
    """Train ``members`` (all at iteration ``start``) to ``end`` as one vmapped computation,
    updating ``states`` in place and writing each member's ``last.pt`` on schedule."""
    import torch

    from mpreg.policy.train import _EMA

    k, device = len(members), cfg.device
    active = weights[0].active()
    stk = _stack(prep, cfg, states)
    params, names, base = stk.params, stk.names, stk.base
    scale = {
        t: torch.tensor([float(getattr(w, t)) for w in weights], device=device) for t in active
    }
    batched, fields = _batched_loss(stk, active)
    windows = [LossWindow(st.history) for st in states]
    bar, task = _progress_bar(progress, members, cfg.iterations, start)
    base.train()
    try:
        for it in range(start, end):
            xs = [base.loss_inputs(draw_batch(prep, cfg, stk.gens[i]), active, stk.gens[i])
                  for i in range(k)]  # fmt: skip
            x = {f: torch.stack([getattr(v, f) for v in xs]) for f in fields
                 if getattr(xs[0], f) is not None}  # fmt: skip
            total, terms = batched(params, x, scale)
            stk.opt.zero_grad(set_to_none=True)
            total.sum().backward()
            if cfg.grad_clip > 0:
                _clip_per_member([params[nm] for nm in names], cfg.grad_clip)
            stk.opt.step()
            stk.sched.step()
            d = _EMA.decay(stk.decay)  # type: ignore[arg-type]
            with torch.no_grad():
                for nm in names:
                    stk.ema[nm].mul_(d).add_(params[nm].detach(), alpha=1.0 - d)
            stk.decay.step += 1
            tot = total.detach().cpu()
            vals = {t: v.detach().cpu() for t, v in terms.items()}
            for i in range(k):
                windows[i].add({**{t: float(v[i]) for t, v in vals.items()}, "loss": float(tot[i])})
            done = it + 1
            if done % cfg.log_every == 0 or done == cfg.iterations:
                for w in windows:
                    w.close(done)
                if bar is not None:
                    mean = sum(s.history[-1]["loss"] for s in states) / k
                    bar.update(task, loss=f"mean loss {mean:.4f}")
            if bar is not None:
                bar.update(task, completed=done)
            if done % cfg.checkpoint_every == 0 or done == end:
                stk.to_states(states, done)
                for m, st in zip(members, states, strict=True):
                    st.save(Path(m.out_dir) / LAST)
    finally:
        if bar is not None:
            bar.stop()


def _member_dict(base: Any, member_params: dict[str, Any]) -> dict[str, Any]:
    """A member's ``state_dict`` (solo layout): its parameters with the shared buffers."""
    sd = base.state_dict()
    return {n: (member_params[n] if n in member_params else v).detach().clone()
            for n, v in sd.items()}  # fmt: skip


def _stack_optimizer(per_member: Sequence[dict[str, Any]], device: str) -> dict[str, Any]:
    """The members' solo AdamW states as one state over the stacked parameters."""
    import torch

    first = per_member[0]
    state: dict[int, dict[str, Any]] = {}
    for pid in first["state"]:
        ent: dict[str, Any] = {}
        for key, v in first["state"][pid].items():
            if key == "step":  # the same count for every member
                ent[key] = v.clone() if hasattr(v, "clone") else v
            else:
                ent[key] = torch.stack([m["state"][pid][key] for m in per_member]).to(device)
        state[pid] = ent
    return {"state": state, "param_groups": first["param_groups"]}


def _member_optimizer(stacked: dict[str, Any], i: int) -> dict[str, Any]:
    """Member ``i``'s slice of the stacked AdamW state, in the solo layout."""
    state = {}
    for pid, ent in stacked["state"].items():
        state[pid] = {
            key: (v.clone() if key == "step" else v[i].detach().clone()) for key, v in ent.items()
        }
    return {"state": state, "param_groups": stacked["param_groups"]}


def _clip_per_member(stacked: Sequence[Any], max_norm: float) -> None:
    """`torch.nn.utils.clip_grad_norm_` applied to each member's slice on its own."""
    import torch

    grads = [p.grad for p in stacked if p.grad is not None]
    if not grads:
        return
    norms = torch.stack([torch.linalg.vector_norm(g.flatten(1), 2, dim=1) for g in grads])
    total = torch.linalg.vector_norm(norms, 2, dim=0)  # (K,)
    coef = torch.clamp(max_norm / (total + 1e-6), max=1.0)
    for g in grads:
        g.mul_(coef.view(-1, *([1] * (g.dim() - 1))))


def _progress_bar(progress: bool, members: Sequence[Member], total: int, start: int) -> Any:
    """The ensemble's stderr progress bar, as a solo training's (None without ``progress``)."""
    if not progress:
        return None, None
    label = ", ".join(f"{m.setting} seed {m.seed}" for m in members)
    return training_bar(f"train ensemble of {len(members)} ({label})", total, start)
