"""Benchmark of the MuJoCo stand-in: env steps/s, real-time factor, overhead over raw mj_step.

Run: ``python bench/bench_sim.py [--episodes 3] [--image-size 96]``. The raw baseline replays
the same number of physics substeps with ``mujoco.mj_step`` on the env's own model and data
(same contacts, same state distribution), so the ratio is the env's Python overhead.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from mpreg.sim.env import InsertionEnv  # noqa: E402
from mpreg.sim.scripted import ScriptedDemonstrator  # noqa: E402


def _scripted_actions(env: InsertionEnv, seed: int) -> list[np.ndarray]:
    demo = ScriptedDemonstrator(seed, policy_hz=env.config.policy_hz)
    obs, info = env.reset(seed)
    demo.reset(obs, info)
    actions = []
    while True:
        a = demo.act(obs, info)
        actions.append(a)
        obs, _, term, trunc, info = env.step(a)
        if term or trunc:
            return actions


def bench_env(episodes: int) -> dict[str, float]:
    """Time env.step on pre-planned scripted actions, then raw mj_step on the same torques."""
    env = InsertionEnv(condition="seen")
    m, d = env.model, env.data
    plans = [_scripted_actions(env, seed) for seed in range(episodes)]
    steps, sim_t, wall = 0, 0.0, 0.0
    for seed, actions in enumerate(plans):
        env.reset(seed)
        t0 = time.perf_counter()
        for a in actions:
            env.step(a)
        wall += time.perf_counter() - t0
        steps += len(actions)
        sim_t += d.time
    # Record the torques the controller held for each control step (untimed run) ...
    orig = mujoco.mj_step
    ctrls: list[list[tuple[np.ndarray, int]]] = []
    for seed, actions in enumerate(plans):
        log: list[tuple[np.ndarray, int]] = []

        def spy(model, data, nstep=1, _log=log):
            _log.append((data.ctrl.copy(), nstep))
            orig(model, data, nstep)

        mujoco.mj_step = spy
        try:
            env.reset(seed)
            for a in actions:
                env.step(a)
        finally:
            mujoco.mj_step = orig
        ctrls.append(log)
    # ... and replay them with raw mj_step: same substeps, same states and contacts.
    raw, n_sub = 0.0, 0
    for seed, log in enumerate(ctrls):
        env.reset(seed)
        t0 = time.perf_counter()
        for c, nstep in log:
            d.ctrl[:] = c
            mujoco.mj_step(m, d, nstep)
        raw += time.perf_counter() - t0
        n_sub += sum(n for _, n in log)
    env.close()
    return {
        "env_steps_per_s": steps / wall,
        "sim_seconds": sim_t,
        "real_time_factor": sim_t / wall,
        "episode_wall_s": wall / episodes,
        "physics_substeps": n_sub,
        "overhead_ratio": wall / raw,
        "raw_s": raw,
        "env_s": wall,
    }


def bench_render(size: int, frames: int = 100) -> float:
    env = InsertionEnv(obs_mode="image", image_size=size)
    env.reset(0)
    env.render()
    t0 = time.perf_counter()
    for _ in range(frames):
        env.render()
    rate = frames / (time.perf_counter() - t0)
    env.close()
    return rate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--image-size", type=int, default=96)
    args = ap.parse_args()
    r = bench_env(args.episodes)
    print(f"env steps/s (policy steps)   : {r['env_steps_per_s']:.1f}")
    print(f"real-time factor             : {r['real_time_factor']:.1f}x")
    print(
        f"state-mode episode wall time : {r['episode_wall_s']:.3f} s "
        f"({r['sim_seconds'] / args.episodes:.1f} s simulated)"
    )
    print(f"physics substeps             : {r['physics_substeps']}")
    print(
        f"env {r['env_s']:.3f} s vs raw mj_step {r['raw_s']:.3f} s (same substeps, "
        f"replayed torques): overhead {r['overhead_ratio']:.2f}x (target <= 1.5x)"
    )
    try:
        fps = bench_render(args.image_size)
        print(f"image render rate ({args.image_size}x{args.image_size}) : {fps:.0f} frames/s")
    except Exception as exc:  # rendering stack missing
        print(f"image render rate            : unavailable ({exc})")


if __name__ == "__main__":
    main()
