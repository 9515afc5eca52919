"""Policy benchmark: inference latency per action chunk and training iterations per second.

    python bench/bench_policy.py [--paper-iters 3] [--train-iters 20] [--device cpu|cuda]

* latency: one DDIM chunk (batch 1, 10 steps) of the ``cpu`` preset with one thread; target
  ≤ 20 ms (so the 10–20 Hz of the paper holds on one laptop core); also the ``paper``
  preset (ResNet-18 image encoder) on the chosen device.
* training throughput (iterations/s, full setting: every term active) of each preset on
  synthetic data of the sim's shape, the paper preset only for a few iterations on CPU.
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


def _demos(image: bool):
    from mpreg.policy.synthetic import make_demos

    return make_demos(n_episodes=4, length=60, seed=0, image=image, image_size=96)


def _model(name: str, device: str):
    from mpreg.policy.config import preset
    from mpreg.policy.data import (
        ACTION_MIN_HALF_RANGE,
        STATE_MIN_HALF_RANGE,
        MinMax,
        build_windows,
        state_indices,
        state_layout,
    )
    from mpreg.policy.model import DiffusionPolicy

    cfg = preset(name, device=device)
    ds = _demos(cfg.policy.obs_mode == "image")
    names = ds.meta["state_names"]
    layout = state_layout(names, len(names))
    sel = state_indices(layout, cfg.policy.obs_mode)
    win = build_windows(ds, sel, layout.ee_pos, cfg.policy.obs_horizon, cfg.policy.pred_horizon)
    model = DiffusionPolicy(
        cfg.policy,
        cfg.reg,
        layout.select(sel),
        MinMax.fit(win.obs.reshape(-1, win.obs.shape[-1]), STATE_MIN_HALF_RANGE),
        MinMax.fit(win.action.reshape(-1, 11), ACTION_MIN_HALF_RANGE),
    )
    return cfg, ds, win, model.to(device).eval()


def latency(name: str, device: str, reps: int = 30) -> dict[str, float]:
    cfg, ds, win, model = _model(name, device)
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


def train_speed(name: str, device: str, iters: int) -> dict[str, float]:
    from mpreg.policy.config import setting_weights
    from mpreg.policy.model import Batch

    cfg, ds, win, model = _model(name, device)
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    gen = torch.Generator().manual_seed(0)
    w = setting_weights("full")
    images = None
    if cfg.policy.obs_mode == "image":
        images = [torch.from_numpy(ep["image"]) for ep in ds.episodes]
    bs = cfg.batch_size

    def step():
        idx = torch.randint(0, len(win.obs), (bs,), generator=gen)
        img = None
        if images is not None:
            fi = win.frame_index[idx.numpy()]
            img = torch.stack([torch.stack([images[e][s] for e, s in row]) for row in fi])
        b = Batch(
            torch.from_numpy(win.obs)[idx],
            torch.from_numpy(win.action)[idx],
            torch.from_numpy(win.p0)[idx],
            img,
        )
        loss, _ = model.compute_loss(b, w, gen)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(iters):
        step()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    dt = time.perf_counter() - t0
    return {"iterations_per_s": iters / dt, "batch_size": bs, "iterations_timed": iters}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--train-iters", type=int, default=20)
    ap.add_argument("--paper-iters", type=int, default=3)
    ap.add_argument("--skip-paper", action="store_true")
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
    res["latency_cpu_preset"] = latency("cpu", args.device)
    res["train_smoke"] = train_speed("smoke", args.device, args.train_iters)
    res["train_cpu"] = train_speed("cpu", args.device, args.train_iters)
    if not args.skip_paper:
        res["latency_paper_preset"] = latency(
            "paper", args.device, reps=5 if args.device == "cpu" else 30
        )
        res["train_paper"] = train_speed("paper", args.device, args.paper_iters)
    json.dump(res, sys.stdout, indent=2)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
