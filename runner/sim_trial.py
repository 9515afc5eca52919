"""Run one trial in the MuJoCo cell: load (and verify) the checkpoint, roll out, make a record.

Workers cache the policy per checkpoint file and one env per configuration, so a process
running many trials pays the load cost once. Everything here runs in worker processes too.
"""

from __future__ import annotations

import math
import os
from typing import Any

from mpreg.ledger.clock import utcnow as _now
from mpreg.ledger.errors import MpregError
from mpreg.runner.plan import TrialSpec

_POLICIES: dict[str, Any] = {}
_ENVS: dict[str, Any] = {}
_VERIFIED: set[tuple[str, str, int, int]] = set()  # (path, sha256, mtime_ns, size)


def _verify_checkpoint_file(path: str, sha256: str, cache: str) -> None:
    """Check a checkpoint file's hash against the ledger's, once per file state (re-hashed
    whenever its mtime or size changed; a changed file drops the ``cache`` entry built from it)."""
    from mpreg.policy.checkpoint import checkpoint_sha256

    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise MpregError(f"checkpoint file not found: {path}") from None
    key = (path, sha256, st.st_mtime_ns, st.st_size)
    if key not in _VERIFIED:
        actual = checkpoint_sha256(path)
        if actual != sha256:
            raise MpregError(
                f"checkpoint {path} has sha256 {actual[:12]}, the ledger expects {sha256[:12]}"
            )
        _VERIFIED.add(key)
        _POLICIES.pop(cache, None)


def load_verified_policy(path: str, sha256: str, setting: str) -> Any:
    """Load a checkpoint after checking its file hash and setting against the ledger's."""
    from mpreg.policy.checkpoint import load_policy

    _verify_checkpoint_file(path, sha256, path)
    if path not in _POLICIES:
        policy = load_policy(path)
        if policy.meta.get("setting") != setting:
            raise MpregError(
                f"checkpoint {path} is for setting {policy.meta.get('setting')!r}, "
                f"the slot needs {setting!r}"
            )
        _POLICIES[path] = policy
    return _POLICIES[path]


def load_verified_foreign(factory: str, path: str, sha256: str) -> Any:
    """Build a foreign policy (``runner.policy_api``) from its checkpoint file after checking
    the file's hash against the ledger's (cached per factory and file, re-hashed on change)."""
    from mpreg.runner.policy_api import build_policy

    cache = f"{factory}|{path}"
    _verify_checkpoint_file(path, sha256, cache)
    if cache not in _POLICIES:
        _POLICIES[cache] = build_policy(factory, path)
    return _POLICIES[cache]


def policy_for(spec: TrialSpec) -> Any:
    """The policy a spec runs: mpreg's checkpoint loader, or the spec's foreign factory."""
    if spec.policy:
        return load_verified_foreign(spec.policy, spec.checkpoint_path, spec.checkpoint_sha256)
    return load_verified_policy(spec.checkpoint_path, spec.checkpoint_sha256, spec.setting)


def _env_for(env_kwargs: dict[str, Any]):
    import json

    from mpreg.sim.env import EnvConfig, InsertionEnv

    key = json.dumps(env_kwargs, sort_keys=True, default=str)
    env = _ENVS.get(key)
    if env is None:
        if len(_ENVS) > 8:
            for old in _ENVS.values():
                old.close()
            _ENVS.clear()
        env = _ENVS[key] = InsertionEnv(EnvConfig(**env_kwargs))
    return env


def _exit_with_parent(parent: int, every_s: float = 0.5) -> None:
    """Watch the parent from a daemon thread; end this worker at once if the parent is gone
    (killed, even by SIGKILL), so no worker outlives the run that started it."""
    import threading
    import time

    def watch() -> None:
        while True:
            time.sleep(every_s)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="mpreg-parent-watch", daemon=True).start()


def init_worker(threads: int = 1) -> None:
    """Process-pool initialiser: one torch thread, ignore SIGINT (the parent handles Ctrl-C),
    exit when the parent does."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _exit_with_parent(os.getppid())
    import torch

    torch.set_num_threads(threads)


def prepare_sim_trial(spec: TrialSpec) -> None:
    """Check and load a spec's checkpoint in this process before its slot is marked started,
    so a refused checkpoint never leaves a started slot behind (cached per checkpoint file)."""
    policy_for(spec)


def run_sim_trial(spec: TrialSpec) -> dict[str, Any]:
    """Execute one trial in simulation and return the ledger record for it."""
    policy = policy_for(spec)
    env = _env_for(spec.env)
    started = _now()
    outcome = rollout(policy, env, spec.seed)
    return outcome_record(spec, outcome, started, _now(), runner="sim")


def rollout(policy: Any, env: Any, seed: int) -> Any:
    """One episode of ``policy`` in ``env`` from ``seed``; returns its `TrialOutcome`."""
    obs, _info = env.reset(seed=seed)
    policy.reset(seed=seed)
    while True:
        obs, _reward, terminated, truncated, info = env.step(policy.act(obs))
        if terminated or truncated:
            return info["outcome"]


run_sim_trial.prepare = prepare_sim_trial  # type: ignore[attr-defined]  # run_plan's hook


def outcome_record(
    spec: TrialSpec,
    outcome: Any,
    started: str,
    ended: str,
    runner: str,
    operator: str | None = None,
    note: str | None = None,
) -> dict[str, Any]:
    """The ledger record of a finished trial (sim or real)."""
    metrics = {k: (None if v is None or (isinstance(v, float) and not math.isfinite(v))
                   else float(v)) for k, v in outcome.metrics.items()}  # fmt: skip
    run_params = dict(spec.run_params)
    if outcome.condition_params:
        run_params["realised"] = outcome.condition_params
    return {
        "setting": spec.setting,
        "condition": spec.condition,
        "seed": spec.seed,
        "checkpoint_id": spec.checkpoint_id,
        "runner": runner,
        "operator": operator,
        "started_at": started,
        "ended_at": ended,
        "success": bool(outcome.success),
        "abort": bool(outcome.aborted),
        "abort_reason": outcome.abort_reason,
        "note": note,
        "phase_reached": outcome.phase_reached,
        "protocol_id": spec.protocol_id,
        "slot_id": spec.slot_id,
        "run_params": run_params,
        **metrics,
    }
