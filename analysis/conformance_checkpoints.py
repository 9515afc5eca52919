"""Conformance checks of the checkpoints and training runs: each used its setting's locked
weights, demonstrations and training config, and the protocol's runs and training mode."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping
from typing import Any

from mpreg.analysis.conformance_context import (
    VIOLATION,
    WARNING,
    _close,
    _Collector,
    _Context,
)


def _check_checkpoint_setting(out: _Collector, ctx: _Context) -> None:
    """checkpoint_setting: a slot ran a checkpoint of its own setting, and every checkpoint
    used belongs to a declared setting."""
    for t in ctx.attached:
        slot = ctx.slot_of(t)
        if slot is not None and slot["setting"] != t["setting"]:
            ck = ctx.checkpoints.get(int(t["checkpoint_id"]), {})
            out.add(
                "checkpoint_setting", VIOLATION,
                f"slot {slot['position']} is {slot['setting']} but ran a "
                f"{ck.get('setting', t['setting'])} checkpoint",
                [t["id"]],
            )  # fmt: skip
    settings = set(ctx.p.setting_names)
    for cid, tids in ctx.used.items():
        if ctx.checkpoints[cid]["setting"] not in settings:
            out.add(
                "checkpoint_setting", VIOLATION,
                f"{ctx.label(cid)}: setting not declared by the protocol", tids,
            )  # fmt: skip


def _check_checkpoint_weights(out: _Collector, ctx: _Context) -> None:
    """checkpoint_weights: each checkpoint of a declared setting used its locked weights."""
    settings = set(ctx.p.setting_names)
    for cid, tids in ctx.used.items():
        ck = ctx.checkpoints[cid]
        if ck["setting"] in settings:
            _weights(out, ctx.label(cid), ck, ctx.p.setting(ck["setting"]).weights, tids)


def _check_checkpoint_demos(out: _Collector, ctx: _Context) -> None:
    """checkpoint_demos: checkpoints were trained on the pinned demonstrations (unpinned: on
    one recorded dataset)."""
    design = ctx.p.design
    demos_seen: dict[Any, list[int]] = defaultdict(list)
    for cid, tids in ctx.used.items():
        ck = ctx.checkpoints[cid]
        demos_seen[ck.get("demos_sha256")].extend(tids)
        if design.demos_pinned and ck.get("demos_sha256") != design.demos_sha256:
            out.add(
                "checkpoint_demos", VIOLATION,
                f"{ctx.label(cid)}: trained on demonstrations "
                f"{str(ck.get('demos_sha256'))[:12]}, protocol pins {design.demos_sha256[:12]}",
                tids,
            )  # fmt: skip
    if design.demos_pinned:
        return
    if None in demos_seen:
        out.add(
            "checkpoint_demos", VIOLATION,
            "checkpoints with no recorded demonstrations hash", demos_seen[None],
        )  # fmt: skip
    known = [h for h in demos_seen if h is not None]
    if len(known) > 1:
        out.add(
            "checkpoint_demos", VIOLATION,
            f"checkpoints trained on {len(known)} different demonstration datasets",
            [i for h in known for i in demos_seen[h]],
        )  # fmt: skip


def _check_demos_unpinned(out: _Collector, ctx: _Context) -> None:
    """demos_unpinned: the protocol leaves the demonstrations unpinned (a warning)."""
    if not ctx.p.design.demos_pinned:
        out.add(
            "demos_unpinned", WARNING,
            'the protocol does not pin the demonstrations (design.demos_sha256 = "any")',
        )  # fmt: skip


def _check_checkpoint_config(out: _Collector, ctx: _Context) -> None:
    """checkpoint_config: each checkpoint's training config matches the protocol."""
    for cid, tids in ctx.used.items():
        _config(out, ctx.p, ctx.label(cid), ctx.checkpoints[cid], tids)


def _check_training_runs(out: _Collector, ctx: _Context) -> None:
    """training_runs: each setting ran the declared number of independent training runs."""
    runs: dict[str, set[Any]] = defaultdict(set)
    for t in ctx.attached:
        ck = ctx.checkpoints[int(t["checkpoint_id"])]
        seed = ck.get("training_seed")
        runs[t["setting"]].add(("seed", seed) if seed is not None else ("ckpt", ck["id"]))
    want = ctx.p.design.training_runs_per_setting
    for s in ctx.p.setting_names:
        if s in runs and len(runs[s]) < want:
            out.add(
                "training_runs", VIOLATION,
                f"{s}: {len(runs[s])} independent training run(s) (distinct checkpoints and "
                f"training seeds), {want} declared",
                [int(t["id"]) for t in ctx.attached if t["setting"] == s],
            )  # fmt: skip


def _protocol_checkpoints(ctx: _Context) -> dict[int, list[int]]:
    """The protocol's registered checkpoints -> their attached trials: those its trials ran,
    and those `train --locked` would keep for one of its (setting, training seed) runs."""
    runs = {(s.name, seed): dict(s.weights) for s in ctx.p.settings
            for seed in ctx.p.design.training_seeds}  # fmt: skip
    found = {cid: list(tids) for cid, tids in ctx.used.items()}
    for cid, ck in ctx.checkpoints.items():
        w = runs.get((ck["setting"], ck.get("training_seed")))
        got = ck.get("weights") or {}
        if (
            w is not None
            and not ck.get("external")
            and all(k in got and _close(got[k], v) for k, v in w.items())
        ):
            found.setdefault(cid, [])
    return found


def _check_training_mode(out: _Collector, ctx: _Context) -> None:
    """training_mode: each of the protocol's registered checkpoints was trained in its declared
    mode (solo unless ``design.training_mode`` says ensemble; violation), and a training
    deviation recorded in a checkpoint (``train --locked --deviation``) is shown (warning)."""
    design = ctx.p.design
    for cid, tids in sorted(_protocol_checkpoints(ctx).items()):
        cfg = ctx.checkpoints[cid].get("config")
        if not isinstance(cfg, dict):
            continue  # no config recorded: checkpoint_config says so
        mode = cfg.get("training_mode")
        kind = mode.get("kind", "solo") if isinstance(mode, dict) else "solo"
        size = int(mode.get("size") or 1) if isinstance(mode, dict) else 1
        got = "solo" if kind == "solo" else f"{kind} {size}"
        if kind != design.mode or (kind == "ensemble" and size > int(design.ensemble_size or 1)):
            want = "solo" if design.mode == "solo" else f"ensemble of up to {design.ensemble_size}"
            declared = "" if design.training_mode else " (design.training_mode not declared)"
            out.add(
                "training_mode", VIOLATION,
                f"{ctx.label(cid)}: trained {got}, the protocol trains {want}{declared}", tids,
            )  # fmt: skip
        for reason in cfg.get("deviations") or ():
            out.add(
                "training_mode", WARNING,
                f"{ctx.label(cid)}: trained with a recorded deviation: {reason}", tids,
            )  # fmt: skip


def _weights(
    out: _Collector, label: str, ck: Mapping[str, Any], want: Mapping[str, float], tids: list[int]
) -> None:
    got = ck.get("weights")
    if not got:
        out.add("checkpoint_weights", VIOLATION, f"{label}: no loss weights recorded", tids)
        return
    diffs = [
        f"{k}={got.get(k)!r} (locked {v:g})"
        for k, v in want.items()
        if k not in got or not _close(got[k], v)
    ]
    extra = [k for k in got if k not in want and got[k]]
    if diffs or extra:
        out.add(
            "checkpoint_weights", VIOLATION,
            f"{label}: weights differ from the protocol: {', '.join(diffs + extra)}", tids,
        )  # fmt: skip


def _config(out: _Collector, p: Any, label: str, ck: Mapping[str, Any], tids: list[int]) -> None:
    cfg = ck.get("config")
    if not isinstance(cfg, dict):
        out.add(
            "checkpoint_config", WARNING,
            f"{label}: no training config recorded (preset, observation mode and conventions "
            "unverifiable)",
            tids,
        )  # fmt: skip
        return
    problems = []
    preset = cfg.get("preset")
    if preset is not None and preset != p.design.policy_preset:
        problems.append(f"preset {preset!r} (locked {p.design.policy_preset!r})")
    pol = cfg.get("policy")
    if isinstance(pol, dict) and pol.get("obs_mode") not in (None, p.design.observation):
        problems.append(f"obs_mode {pol.get('obs_mode')!r} (locked {p.design.observation!r})")
    reg = cfg.get("reg")
    if isinstance(reg, dict):
        for k in p.conventions.NUMERIC:
            if k in reg and not _close(reg[k], getattr(p.conventions, k)):
                problems.append(f"reg.{k} {reg[k]!r} (locked {getattr(p.conventions, k)!r})")
    if problems:
        out.add(
            "checkpoint_config", VIOLATION,
            f"{label}: trained differently from the protocol: {', '.join(problems)}", tids,
        )  # fmt: skip
