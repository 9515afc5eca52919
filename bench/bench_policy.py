"""Policy benchmark: inference latency per action chunk and training iterations/s per core.

    python bench/bench_policy.py [--paper-iters 3] [--train-iters 20] [--device cpu|cuda]

For every preset (``smoke``, ``cpu``, ``cpu-object``, ``cpu-image``, ``paper``):
* latency: one DDIM chunk (batch 1, 10 steps) with one thread; target ≤ 20 ms for the CPU
  presets (so the 10–20 Hz of the paper holds on one laptop core);
* training throughput on one thread (iterations/s per core) with the protocol's `neither`
  terms (L_diff + λ_BC·L_BC) and with every term active (`full` plus L_eqv), on real
  scripted demonstrations of the sim cell (recorded into a temporary directory, rendered at
  the preset's image size for image presets); the paper preset only for a few iterations on
  a CPU. ``ratio_to_cpu`` is each preset's cost per iteration over the ``cpu`` preset's,
  measured in the same run (what the presets' training budgets are compared by).
Prints one JSON document on stdout.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time

import numpy as np
import torch

_DEMOS: dict[tuple[bool, int], object] = {}


def _demos(image: bool, size: int):
    """Two scripted demonstrations of the sim cell (state, or images at ``size`` px)."""
    import tempfile

    from mpreg.sim.demos import record_demos

    key = (image, size)
    if key not in _DEMOS:
        out = tempfile.mkdtemp(prefix="mpreg-bench-demos-")
        _DEMOS[key] = record_demos(
            out, n=2, seed=0, obs_mode="image" if image else "state", image_size=size
        )
    return _DEMOS[key]


def _config(name: str, **extra):
    """The TrainConfig of ``name``: a preset, or ``PRESET+key=value[+key=value]`` for a
    preset with top-level TrainConfig overrides (values read as JSON), e.g.
    ``cpu-object-contact+obs_noise_m=0.0005`` (issue 23's `rc-noise`)."""
    from mpreg.policy.config import preset

    base, *pairs = name.split("+")
    over = {}
    for kv in pairs:
        k, v = kv.split("=", 1)
        over[k] = json.loads(v)
    return preset(base, **over, **extra)


def _model(name: str, device: str):
    from mpreg.policy.data import ACTION_MIN_HALF_RANGE, STATE_MIN_HALF_RANGE, MinMax
    from mpreg.policy.model import DiffusionPolicy
    from mpreg.policy.train import network_windows

    cfg = _config(name, device=device)
    ds = _demos(cfg.policy.obs_mode == "image", cfg.policy.image_size[0])
    nw = network_windows(ds, cfg)
    win, lay, obs, act, p0 = nw.windows, nw.layout, nw.obs, nw.action, nw.p0
    fo, fa = obs.numpy(), act.numpy()
    model = DiffusionPolicy(
        cfg.policy,
        cfg.reg,
        lay,
        MinMax.fit(fo.reshape(-1, fo.shape[-1]), STATE_MIN_HALF_RANGE),
        MinMax.fit(fa.reshape(-1, 11), ACTION_MIN_HALF_RANGE),
    )
    return cfg, ds, win, model.to(device).eval(), (obs, act, p0)


def latency(name: str, device: str, reps: int = 30) -> dict[str, float]:
    cfg, ds, win, model, _ = _model(name, device)
    obs = torch.from_numpy(win.obs[:1])
    img = None
    if cfg.policy.obs_mode == "image":
        img = torch.from_numpy(np.stack([ds.episodes[0]["image"][:2]]))
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        model.sample(obs, img, gen, 10)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        model.sample(obs, img, gen, 10)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1000
    return {
        "median_ms": float(np.median(ms)),
        "p90_ms": float(np.percentile(ms, 90)),
        "ddim_steps": 10,
    }


def trainer(name: str, device: str, terms: str = "full"):
    """A function that runs ``n`` training iterations of a preset and returns the seconds."""
    from mpreg.policy.config import LossWeights, setting_weights
    from mpreg.policy.model import Batch
    from mpreg.policy.train import noisy_points

    cfg, ds, win, model, (obs, act, p0) = _model(name, device)
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    gen = torch.Generator().manual_seed(0)
    w = setting_weights("full") if terms == "full" else LossWeights(bc=0.1)
    images = None
    if cfg.policy.obs_mode == "image":
        images = [torch.from_numpy(ep["image"]) for ep in ds.episodes]
    bs = cfg.batch_size
    groups = model.layout.groups
    in_frame = bool(cfg.policy.task_frame)  # windows already as the network sees them

    def step():
        idx = torch.randint(0, len(win.obs), (bs,), generator=gen)
        img = None
        if images is not None:
            fi = win.frame_index[idx.numpy()]
            img = torch.stack([torch.stack([images[e][s] for e, s in row]) for row in fi])
        o = obs[idx]
        if cfg.obs_noise_m > 0:  # as policy.train.draw_batch does
            o = noisy_points(o, groups, cfg.obs_noise_m, gen)
        b = Batch(o, act[idx], p0[idx], img, in_frame)
        loss, _ = model.compute_loss(b, w, gen)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()

    def run(n: int) -> float:
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(n):
            step()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        return time.perf_counter() - t0

    return run, bs


def train_speeds(
    names: list[str], device: str, iters: dict[str, int], rounds: int, terms: str
) -> dict[str, dict[str, float]]:
    """Seconds per iteration of each preset, interleaved: ``rounds`` rounds, each timing one
    block of every preset in turn, so load from other jobs on a shared machine falls on all
    of them alike; the median block is reported."""
    runs = {n: trainer(n, device, terms) for n in names}
    blocks: dict[str, list[float]] = {n: [] for n in names}
    for _ in range(rounds):
        for n in names:
            blocks[n].append(runs[n][0](iters[n]) / iters[n])
    out = {}
    for n in names:
        spi = float(np.median(blocks[n]))
        out[n] = {
            "iterations_per_s": 1.0 / spi,
            "seconds_per_iteration": spi,
            "blocks_s_per_it": blocks[n],
            "batch_size": runs[n][1],
            "iterations_per_block": iters[n],
            "terms": terms,
        }
    return out


def preset_iterations(name: str) -> int:
    return _config(name).iterations


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--train-iters", type=int, default=20)
    ap.add_argument("--paper-iters", type=int, default=3)
    ap.add_argument("--skip-paper", action="store_true")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved timing rounds")
    ap.add_argument("--presets", nargs="+", default=None, help="which (cpu is always timed)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    res: dict[str, object] = {
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "threads": args.threads,
        "device": args.device,
    }
    if args.device.startswith("cuda"):
        res["gpu"] = torch.cuda.get_device_name(0)
    presets = ["smoke", "cpu", "cpu-object", "cpu-image"] + ([] if args.skip_paper else ["paper"])
    if args.presets:  # the ratios are to cpu, so it is timed beside them
        presets = ["cpu"] + [p for p in args.presets if p != "cpu"]
    iters = {n: (args.paper_iters if n == "paper" else args.train_iters) for n in presets}
    for name in presets:
        n_lat = 5 if name == "paper" and args.device == "cpu" else 30
        res[name] = {"latency": latency(name, args.device, reps=n_lat)}
    for terms in ("neither", "full"):
        speeds = train_speeds(presets, args.device, iters, args.rounds, terms)
        base = speeds["cpu"]["seconds_per_iteration"]
        for name in presets:
            speeds[name]["ratio_to_cpu"] = speeds[name]["seconds_per_iteration"] / base
            res[name][f"train_{terms}"] = speeds[name]
    for name in presets:
        it = preset_iterations(name)
        r = res[name]["train_neither"]
        r["preset_iterations"] = it
        r["run_minutes_at_this_speed"] = it * r["seconds_per_iteration"] / 60
        r["run_cost_ratio_to_cpu"] = r["run_minutes_at_this_speed"] / (
            preset_iterations("cpu") * res["cpu"]["train_neither"]["seconds_per_iteration"] / 60
        )
    json.dump(res, sys.stdout, indent=2)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
