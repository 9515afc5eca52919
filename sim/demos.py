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
SHIPPED_FORMAT = "mpreg-shipped-demos/1"
# Largest absolute difference, over every state and action entry, at which a recording still
# counts as the same demonstrations (docs/sim.md): 1e-4 is 0.1 mm / 0.1 mrad / 0.1 mN, far
# below the cell's 0.5 mm insertion clearance and far above float32 rounding of these values.
DEMOS_ATOL = 1e-4
BIT_IDENTICAL, WITHIN_TOLERANCE, DIFFERENT = "bit-identical", "within tolerance", "different"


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
    """The versions a recording depends on (kept as before: mpreg, mujoco, numpy)."""
    from mpreg.ledger.version import library_versions

    libs = library_versions()
    return {pkg: libs.get(pkg, "unknown") for pkg in ("mpreg", "mujoco", "numpy")}


def record_demos(
    out_dir: str | Path,
    n: int,
    seed: int = 0,
    condition: str = "seen",
    obs_mode: str = "state",
    image_size: int = 96,
    progress: bool = False,
    env_overrides: dict[str, Any] | None = None,
    disturbance: float | None = None,
) -> DemoDataset:
    """Record ``n`` successful scripted demonstrations into ``out_dir``.

    Attempt ``k`` uses episode seed ``seed * 100_000 + k``; failed attempts are not written
    but are listed in ``meta["attempts"]``. ``disturbance`` = None records the scripted
    teleoperator (`sim/scripted.py`, the shipped ``seen-n15-seed0`` recipe); a level >= 0
    records the recovery demonstrator under DART-style disturbances of the executed motion at
    that level (`sim/scripted_recovery.py`): the labels stay the demonstrator's commands.
    """
    from mpreg.sim.env import EnvConfig, InsertionEnv
    from mpreg.sim.scripted_recovery import Disturbance

    if n < 1:
        raise MpregError("n must be >= 1")
    spec = None
    if disturbance is not None:
        try:
            spec = Disturbance(float(disturbance))
        except ValueError as exc:
            raise MpregError(str(exc)) from None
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

        from mpreg.runner.console_progress import progress_bar  # stderr; plain lines in a log

        bar = progress_bar(*Progress.get_default_columns())
        bar.start()
        task = bar.add_task("recording demos", total=n)
    try:
        k = 0
        while len(episodes) < n:
            if k >= n * MAX_ATTEMPTS_FACTOR:
                raise MpregError(f"only {len(episodes)} successes in {k} attempts")
            ep_seed = seed * 100_000 + k
            k += 1
            attempt, arrays = _record_attempt(env, ep_seed, spec, cfg.policy_hz)
            attempts.append(attempt)
            if arrays is None:
                continue
            _write_npz(out / f"episode_{len(episodes):03d}.npz", arrays)
            episodes.append(arrays)
            if bar is not None:
                bar.advance(task)
    finally:
        if bar is not None:
            bar.stop()
        env.close()
    meta = _dataset_meta(out, env, cfg, seed, episodes, attempts, spec)
    (out / "meta.json").write_text(json.dumps(meta, indent=2, default=str) + "\n")
    return DemoDataset(
        episodes=episodes, meta=meta, sha256=meta["dataset_sha256"], path=out, attempts=attempts
    )


def _record_attempt(
    env: Any, ep_seed: int, spec: Any, policy_hz: float
) -> tuple[dict[str, Any], dict[str, np.ndarray] | None]:
    """One demonstration attempt: its ledger of what happened, and its arrays if it succeeded
    (the scripted teleoperator, or the recovery demonstrator under ``spec``'s disturbances)."""
    from mpreg.sim.scripted import ScriptedDemonstrator, run_episode
    from mpreg.sim.scripted_recovery import RecoveryDemonstrator, run_disturbed_episode

    if spec is None:
        demo = ScriptedDemonstrator(ep_seed, policy_hz=policy_hz)
        outcome, states, actions, images = run_episode(env, ep_seed, demo, record=True)
    else:
        demo = RecoveryDemonstrator(ep_seed, policy_hz=policy_hz)
        outcome, states, actions, images = run_disturbed_episode(
            env, ep_seed, spec, demo, record=True
        )
    attempt = {
        "seed": ep_seed,
        "success": outcome.success,
        "abort_reason": outcome.abort_reason,
        "phase_reached": outcome.phase_reached,
        "steps": len(actions),
    }
    if spec is not None:
        attempt["recoveries"] = demo.recoveries
    if not outcome.success:
        return attempt, None
    arrays = {
        "state": np.asarray(states, dtype=np.float32),
        "action": np.asarray(actions, dtype=np.float32),
    }
    if images:
        arrays["image"] = np.asarray(images, dtype=np.uint8)
    return attempt, arrays


def _dataset_meta(
    out: Path,
    env: Any,
    cfg: Any,
    seed: int,
    episodes: list[dict[str, np.ndarray]],
    attempts: list[dict[str, Any]],
    spec: Any,
) -> dict[str, Any]:
    """The dataset's meta.json content, its sha256 over the episodes written to ``out``."""
    sha = dataset_hash(out)
    meta = {
        "format": "mpreg-demos/1",
        "n_episodes": len(episodes),
        "state_names": list(env.state_names),
        "action_names": list(env.action_names),
        "obs_mode": cfg.obs_mode,
        "privileged_state": env.metadata["privileged_state"],
        "policy_hz": cfg.policy_hz,
        "image_size": cfg.image_size if cfg.obs_mode == "image" else None,
        "condition": cfg.condition,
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
    if spec is not None:
        meta["demonstrator"] = "recovery"
        meta["disturbance"] = asdict(spec)
        meta["episode_recoveries"] = [a["recoveries"] for a in attempts if a["success"]]
    return meta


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


def machine_family() -> dict[str, Any]:
    """The CPU a recording ran on, as far as bit-reproducibility goes: vendor, family, model
    name and numpy's SIMD dispatch targets (what differs between machines of one ISA)."""
    import platform

    info: dict[str, Any] = {"machine": platform.machine()}
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        text = ""
    for key, name in (("vendor_id", "vendor"), ("cpu family", "family"), ("model name", "model")):
        for line in text.splitlines():
            if line.split(":")[0].strip() == key:
                info[name] = line.split(":", 1)[1].strip()
                break
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as feats

        info["numpy_simd"] = sorted(k for k, v in feats.items() if v and k.startswith("X86_V"))
    except ImportError:  # pragma: no cover - numpy < 2
        info["numpy_simd"] = []
    return info


@dataclass(frozen=True)
class ShippedDemos:
    """A demonstration dataset shipped with mpreg (``data/demos/NAME``) and its manifest."""

    name: str
    path: Path
    sha256: str
    recipe: dict[str, Any]
    manifest: dict[str, Any]


def shipped_demos() -> list[ShippedDemos]:
    """Every dataset under the package's ``data/demos/`` (each with a manifest.json)."""
    from mpreg.data import data_path

    root = Path(data_path("demos"))
    out = []
    for m in sorted(root.glob("*/manifest.json")) if root.is_dir() else []:
        man = json.loads(m.read_text())
        if man.get("format") != SHIPPED_FORMAT:
            continue
        out.append(ShippedDemos(man["name"], m.parent, man["dataset_sha256"], man["recipe"], man))
    return out


def shipped_for_sha(sha256: str) -> ShippedDemos | None:
    """The shipped dataset with this sha256, if mpreg ships one."""
    return next((s for s in shipped_demos() if s.sha256 == sha256), None)


def shipped_for_recipe(
    n: int,
    seed: int,
    condition: str = "seen",
    obs_mode: str = "state",
    image_size: int = 96,
    disturbance: float | None = None,
) -> ShippedDemos | None:
    """The shipped dataset recorded with these `record_demos` arguments, if any (a recipe
    without ``disturbance`` is the undisturbed scripted teleoperator)."""
    want = {"n": n, "seed": seed, "condition": condition, "obs_mode": obs_mode}
    if obs_mode == "image":
        want["image_size"] = image_size
    want["disturbance"] = None if disturbance is None else float(disturbance)
    for s in shipped_demos():
        if all(s.recipe.get(k) == v for k, v in want.items()):
            return s
    return None


@dataclass(frozen=True)
class DemoComparison:
    """How a recording compares with a reference dataset (`compare_demos`)."""

    status: str  # BIT_IDENTICAL | WITHIN_TOLERANCE | DIFFERENT
    max_abs_diff: float | None  # over every array entry; None when shapes differ
    first_difference: dict[str, Any] | None  # episode, array, step, column (None: identical)
    reason: str
    atol: float = DEMOS_ATOL

    def line(self) -> str:
        """The comparison in one line, for stderr."""
        if self.status == BIT_IDENTICAL:
            return BIT_IDENTICAL
        where = ""
        if self.first_difference:
            f = self.first_difference
            where = (
                f"; first difference in episode {f['episode']} {f['array']} at step "
                f"{f['step']} ({f['name']})"
            )
        if self.status == WITHIN_TOLERANCE:
            worst = f"{self.max_abs_diff:.3g} <= {self.atol:g}"
            return f"{WITHIN_TOLERANCE} (max abs difference {worst}{where})"
        return f"{DIFFERENT} ({self.reason}{where})"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return asdict(self)


def compare_demos(got: DemoDataset, ref: DemoDataset, atol: float = DEMOS_ATOL) -> DemoComparison:
    """Compare two datasets: bit-identical (same sha256), within tolerance (same episodes and
    shapes, every entry within ``atol``) or different (with the first differing entry)."""
    if got.sha256 == ref.sha256:
        return DemoComparison(BIT_IDENTICAL, 0.0, None, "same sha256", atol)
    if len(got) != len(ref):
        return DemoComparison(
            DIFFERENT, None, None, f"{len(got)} episodes here, {len(ref)} in the reference", atol
        )
    seeds_got, seeds_ref = got.meta.get("episode_seeds"), ref.meta.get("episode_seeds")
    if seeds_got and seeds_ref and seeds_got != seeds_ref:
        k = next(i for i, (a, b) in enumerate(zip(seeds_got, seeds_ref, strict=False)) if a != b)
        return DemoComparison(
            DIFFERENT, None, None,
            f"episode {k} comes from attempt seed {seeds_got[k]} here, {seeds_ref[k]} in the "
            "reference (an attempt succeeded on one side only)", atol,
        )  # fmt: skip
    worst = 0.0
    first: dict[str, Any] | None = None
    mismatch = ""
    for i, (eg, er) in enumerate(zip(got.episodes, ref.episodes, strict=True)):
        if sorted(eg) != sorted(er):
            mismatch = mismatch or f"episode {i} holds arrays {sorted(eg)} here, {sorted(er)}"
            continue
        for name in sorted(eg):
            a, b = eg[name], er[name]
            if a.shape != b.shape:
                mismatch = mismatch or (
                    f"episode {i} {name} has shape {a.shape} here, {b.shape} in the reference"
                )
            steps = min(a.shape[0], b.shape[0])
            if a.shape[1:] != b.shape[1:] or not steps:
                continue
            diff = np.abs(a[:steps].astype(np.float64) - b[:steps].astype(np.float64))
            diff = diff.reshape(steps, -1)
            if diff.max() == 0:
                continue
            worst = max(worst, float(diff.max()))
            step, col = (int(v) for v in np.argwhere(diff > 0)[0])
            if first is None or (first["episode"] == i and step < first["step"]):
                names = got.meta.get(f"{name}_names") or [] if a.ndim == 2 else []
                first = {
                    "episode": i, "array": name, "step": step, "column": col,
                    "name": names[col] if col < len(names) else f"entry {col}",
                    "abs_diff": float(diff[step, col]),
                }  # fmt: skip
    if mismatch:
        return DemoComparison(DIFFERENT, worst if first else None, first, mismatch, atol)
    if first is None:  # equal arrays, other bytes (e.g. another npz writer)
        return DemoComparison(WITHIN_TOLERANCE, 0.0, None, "equal arrays, other file bytes", atol)
    status = WITHIN_TOLERANCE if worst <= atol else DIFFERENT
    return DemoComparison(status, worst, first, f"max abs difference {worst:.3g} > {atol:g}", atol)


def demos_for_protocol(pin: str, demos_dir: str | Path | None) -> Path:
    """The demonstrations a locked protocol trains on: ``demos_dir`` when it holds the pinned
    dataset (or nothing is pinned), else the shipped copy of the pin; a pin that is neither
    given nor shipped is refused in one line saying what to do (MpregError)."""
    from mpreg.ledger.protocol_model import ANY_DEMOS

    if pin == ANY_DEMOS:
        if demos_dir is None:
            raise MpregError(
                'the locked protocol pins no demonstrations (demos_sha256 = "any"): '
                "give --demos DIR"
            )
        return Path(demos_dir)
    given = None if demos_dir is None else dataset_hash(demos_dir)
    if given == pin:
        return Path(demos_dir)  # type: ignore[arg-type]
    shipped = shipped_for_sha(pin)
    if shipped is not None and demos_dir is None:
        return shipped.path
    if shipped is not None:
        raise MpregError(
            f"--demos {demos_dir} holds demonstrations {given[:12]}..., the locked protocol "
            f"pins {pin[:12]}...: leave out --demos to train on the shipped copy "
            f"(data/demos/{shipped.name})"
        )
    have = ", ".join(f"{s.sha256[:12]}... ({s.name})" for s in shipped_demos()) or "none"
    here = "" if given is None else f"; --demos {demos_dir} holds {given[:12]}..."
    raise MpregError(
        f"the locked protocol pins demonstrations {pin[:12]}..., which mpreg does not ship and "
        f"this machine does not record (docs/sim.md){here}: train with --demos on a copy of "
        f"that exact dataset, or lock an amendment that pins a shipped dataset (shipped: {have})"
    )


def write_manifest(
    directory: str | Path, name: str, recipe: dict[str, Any], recorded_at: str
) -> dict[str, Any]:
    """Write ``manifest.json`` beside a recorded dataset so it can ship as package data: its
    sha256, the command that recorded it, the library versions and the CPU it was made on."""
    from mpreg.ledger.version import library_versions

    ds = load_demos(directory)
    args = f"--n {recipe['n']} --seed {recipe['seed']} --condition {recipe['condition']}"
    args += f" --obs-mode {recipe['obs_mode']}"
    if recipe["obs_mode"] == "image":
        args += f" --image-size {recipe['image_size']}"
    if recipe.get("disturbance") is not None:
        args += f" --disturbance {recipe['disturbance']:g}"
    man = {
        "format": SHIPPED_FORMAT,
        "name": name,
        "dataset_sha256": ds.sha256,
        "recipe": recipe,
        "command": f"mpreg demos record {args} --out DIR",
        "recorded_at": recorded_at,
        "libraries": library_versions(),
        "cpu": machine_family(),
        "tolerance_atol": DEMOS_ATOL,
    }
    (Path(directory) / "manifest.json").write_text(json.dumps(man, indent=2) + "\n")
    return man
