"""Recording and loading scripted demonstrations, with a content hash a protocol can cite.

Layout: ``out_dir/episode_000.npz`` ... (arrays ``state`` (T, S) float32, ``action`` (T, 11)
float32, ``image`` (T, H, W, 3) uint8 in image mode) and ``out_dir/meta.json``. The hash is
sha256 over the episode files' bytes in sorted file-name order; the npz files are written
with fixed zip timestamps, so the same seed gives the same bytes and hash.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpreg.ledger.errors import MpregError

EPISODE_GLOB = "episode_*.npz"
MAX_ATTEMPTS_FACTOR = 4  # give up after n * factor attempts


@dataclass
class DemoDataset:
    """Loaded demonstrations."""

    episodes: list[dict[str, np.ndarray]]
    meta: dict[str, Any]
    sha256: str
    path: Path | None = None
    attempts: list[dict[str, Any]] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.episodes)


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Deterministic .npz (stored zip entries with a fixed timestamp)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())


def dataset_hash(directory: str | Path) -> str:
    """sha256 over the episode files' bytes, in sorted file-name order."""
    d = Path(directory)
    files = sorted(d.glob(EPISODE_GLOB))
    if not files:
        raise MpregError(f"no episode files in {d}")
    h = hashlib.sha256()
    for f in files:
        h.update(f.read_bytes())
    return h.hexdigest()


def _software_version() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("mpreg", "mujoco", "numpy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "unknown"
    return out


def record_demos(
    out_dir: str | Path,
    n: int,
    seed: int = 0,
    condition: str = "seen",
    obs_mode: str = "state",
    image_size: int = 96,
    progress: bool = False,
    env_overrides: dict[str, Any] | None = None,
) -> DemoDataset:
    """Record ``n`` successful scripted demonstrations into ``out_dir``.

    Attempt ``k`` uses episode seed ``seed * 100_000 + k``; failed attempts are not written
    but are listed in ``meta["attempts"]``.
    """
    from mpreg.sim.env import EnvConfig, InsertionEnv
    from mpreg.sim.scripted import ScriptedDemonstrator, run_episode

    if n < 1:
        raise MpregError("n must be >= 1")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if any(out.glob(EPISODE_GLOB)) or (out / "meta.json").exists():
        raise MpregError(f"{out} already holds a dataset; choose an empty directory")
    cfg = EnvConfig(
        condition=condition, obs_mode=obs_mode, image_size=image_size, **(env_overrides or {})
    )
    env = InsertionEnv(cfg)
    episodes: list[dict[str, np.ndarray]] = []
    attempts: list[dict[str, Any]] = []
    bar = None
    if progress:
        from rich.progress import Progress

        bar = Progress(transient=False)
        bar.start()
        task = bar.add_task("recording demos", total=n)
    try:
        k = 0
        while len(episodes) < n:
            if k >= n * MAX_ATTEMPTS_FACTOR:
                raise MpregError(f"only {len(episodes)} successes in {k} attempts")
            ep_seed = seed * 100_000 + k
            k += 1
            demo = ScriptedDemonstrator(ep_seed, policy_hz=cfg.policy_hz)
            outcome, states, actions, images = run_episode(env, ep_seed, demo, record=True)
            attempts.append(
                {
                    "seed": ep_seed,
                    "success": outcome.success,
                    "abort_reason": outcome.abort_reason,
                    "phase_reached": outcome.phase_reached,
                    "steps": len(actions),
                }
            )
            if not outcome.success:
                continue
            arrays = {
                "state": np.asarray(states, dtype=np.float32),
                "action": np.asarray(actions, dtype=np.float32),
            }
            if images:
                arrays["image"] = np.asarray(images, dtype=np.uint8)
            _write_npz(out / f"episode_{len(episodes):03d}.npz", arrays)
            episodes.append(arrays)
            if bar is not None:
                bar.advance(task)
    finally:
        if bar is not None:
            bar.stop()
        env.close()
    sha = dataset_hash(out)
    meta = {
        "format": "mpreg-demos/1",
        "n_episodes": len(episodes),
        "state_names": list(env.state_names),
        "action_names": list(env.action_names),
        "obs_mode": obs_mode,
        "privileged_state": env.metadata["privileged_state"],
        "policy_hz": cfg.policy_hz,
        "image_size": image_size if obs_mode == "image" else None,
        "condition": condition,
        "condition_magnitudes": env.metadata["condition_magnitudes"],
        "env_config": asdict(cfg),
        "seed": seed,
        "episode_seeds": [a["seed"] for a in attempts if a["success"]],
        "episode_success": [True] * len(episodes),
        "episode_lengths": [int(e["action"].shape[0]) for e in episodes],
        "attempts": attempts,
        "software": _software_version(),
        "dataset_sha256": sha,
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=2, default=str) + "\n")
    return DemoDataset(episodes=episodes, meta=meta, sha256=sha, path=out, attempts=attempts)


def _read_episode(path: Path) -> dict[str, np.ndarray]:
    """One episode's arrays. Never unpickles (``allow_pickle=False``): a file holding Python
    objects, like any unreadable one, is refused in one line and nothing in it runs."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        why = " ".join(str(exc).split()) or type(exc).__name__
        raise MpregError(f"cannot read episode file {path}: {why}") from None


def load_demos(directory: str | Path) -> DemoDataset:
    """Load a dataset and verify its hash against meta.json (MpregError on mismatch)."""
    d = Path(directory)
    meta_path = d / "meta.json"
    if not meta_path.is_file():
        raise MpregError(f"{d} has no meta.json (not a demo dataset)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise MpregError(f"{meta_path}: invalid JSON ({exc.msg})") from None
    sha = dataset_hash(d)
    if sha != meta.get("dataset_sha256"):
        raise MpregError(
            f"dataset hash mismatch in {d}: files hash to {sha[:12]}..., meta.json says "
            f"{str(meta.get('dataset_sha256'))[:12]}..."
        )
    episodes = []
    for f in sorted(d.glob(EPISODE_GLOB)):
        episodes.append(_read_episode(f))
    if len(episodes) != meta.get("n_episodes", len(episodes)):
        raise MpregError(
            f"{d}: meta.json lists {meta.get('n_episodes')} episodes, found {len(episodes)}"
        )
    return DemoDataset(
        episodes=episodes, meta=meta, sha256=sha, path=d, attempts=meta.get("attempts", [])
    )
