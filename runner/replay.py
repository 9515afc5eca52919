"""Replay a logged sim trial: re-simulate it from what the ledger stores, film it, compare.

What a trial row keeps is enough to run it again: its trial seed, its checkpoint (the ledger's
checkpoint record gives the file and its sha256, checked before the file is loaded) and its
``run_params`` (the protocol's criteria, the condition's magnitudes, the observation mode).
The rollout is deterministic under the seed, so the replay must reach the same outcome
(success, abort reason, phase reached), the same drawn condition values and the same metrics
within `METRIC_RTOL`; `replay_trial` says where it does not. Frames come from a renderer of
our own (the scene camera ``overview`` and/or the eye-in-hand ``wrist_cam``), never from the
env's observation renderer, so filming leaves what the policy sees untouched.

Video: MP4 (H.264) through imageio with the ffmpeg binary that the ``imageio-ffmpeg`` wheel
ships; without it an animated GIF through Pillow (`VideoFile.format` says which).
"""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mpreg.ledger.errors import MpregError
from mpreg.ledger.vocabulary import INTERRUPTED

METRIC_RTOL = 1e-6  # relative tolerance on each metric (absolute floor METRIC_ATOL)
METRIC_ATOL = 1e-9
CAMERAS = ("scene", "wrist", "both")
_SCENE_CAMERA = "overview"  # the cell's fixed scene camera (sim/model.py)
_SCENE_SIZE = (336, 448)  # height, width: multiples of 16 (H.264 macro blocks)
_WRIST_SIZE = (336, 336)


@dataclass
class VideoFile:
    """A written video: path, container format (``mp4`` or ``gif``), frames and rate."""

    path: Path
    format: str
    frames: int
    fps: int


@dataclass
class ReplayResult:
    """What a replay did: the logged and replayed outcome, the differences, the files."""

    trial_id: int
    logged: dict[str, Any]
    replayed: dict[str, Any]
    differences: list[str] = field(default_factory=list)
    video: VideoFile | None = None
    trajectory: Path | None = None

    @property
    def reproduced(self) -> bool:
        """True when the replay matched the logged outcome within the stated tolerance."""
        return not self.differences

    def to_dict(self) -> dict[str, Any]:
        """Plain data for the CLI's JSON output."""
        return {
            "trial_id": self.trial_id,
            "reproduced": self.reproduced,
            "differences": list(self.differences),
            "tolerance": {"metrics_rtol": METRIC_RTOL, "metrics_atol": METRIC_ATOL},
            "logged": self.logged,
            "replayed": self.replayed,
            "video": None
            if self.video is None
            else {
                "path": str(self.video.path),
                "format": self.video.format,
                "frames": self.video.frames,
                "fps": self.video.fps,
            },
            "trajectory": None if self.trajectory is None else str(self.trajectory),
        }


def find_trial(ledger: Any, trial_id: int) -> dict[str, Any]:
    """The ledger's row of one trial (corrections applied), or a one-line refusal."""
    for row in ledger.trials():
        if int(row["id"]) == int(trial_id):
            return row
    raise MpregError(f"no trial {trial_id} in the ledger")


def replay_spec(ledger: Any, trial: dict[str, Any]) -> Any:
    """The `TrialSpec` that re-runs a logged sim trial, refusing what cannot be replayed."""
    from mpreg.runner.plan import TrialSpec, _env_kwargs
    from mpreg.runner.policy_api import checkpoint_policy

    tid = trial["id"]
    runner = trial.get("runner")
    if runner != "sim":
        what = {"real": "on the real robot", "rehearsal": "as a rehearsal against the AUBO "
                "simulator"}.get(str(runner), f"by runner {runner!r}")  # fmt: skip
        raise MpregError(f"trial {tid} was run {what}; only sim trials can be replayed")
    if trial.get("abort_reason") == INTERRUPTED:
        raise MpregError(
            f"trial {tid} was interrupted before it ended; it has no outcome to replay"
        )
    params = trial.get("run_params")
    if isinstance(params, str):
        params = json.loads(params)
    if not isinstance(params, dict) or "criteria" not in params or "condition" not in params:
        raise MpregError(
            f"trial {tid} stores no run parameters (criteria, condition), so it cannot be "
            "re-simulated (an imported trial?)"
        )
    ck = ledger.checkpoint(int(trial["checkpoint_id"]))
    if ck is None or not ck.get("path"):
        raise MpregError(f"trial {tid}'s checkpoint has no file path in the ledger")
    cond = params["condition"]
    observation = params.get("observation", "state")
    env = _env_kwargs(params["criteria"], cond["name"], cond.get("magnitudes") or {}, observation)
    return TrialSpec(
        index=0,
        setting=trial["setting"],
        condition=trial["condition"],
        seed=int(trial["seed"]),
        checkpoint_path=str(ck["path"]),
        checkpoint_sha256=str(ck["sha256"]),
        checkpoint_id=int(ck["id"]),
        slot_id=trial.get("slot_id"),
        protocol_id=trial.get("protocol_id"),
        env=env,
        run_params={k: v for k, v in params.items() if k != "realised"},
        policy=checkpoint_policy(ck),
    )


def _logged_outcome(trial: dict[str, Any]) -> dict[str, Any]:
    """The outcome fields of a logged trial (as appended, corrections aside)."""
    from mpreg.ledger.vocabulary import METRICS

    params = trial.get("run_params")
    if isinstance(params, str):
        params = json.loads(params)
    return {
        "success": bool(trial["success"]),
        "abort": bool(trial["aborted"]),
        "abort_reason": trial.get("abort_reason"),
        "phase_reached": trial.get("phase_reached"),
        "metrics": {k: trial.get(k) for k in METRICS},
        "realised": (params or {}).get("realised"),
    }


def _close(a: Any, b: Any) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return math.isclose(float(a), float(b), rel_tol=METRIC_RTOL, abs_tol=METRIC_ATOL)


def compare(logged: dict[str, Any], replayed: dict[str, Any]) -> list[str]:
    """Where a replayed outcome differs from the logged one (empty: reproduced)."""
    out = []
    for key in ("success", "abort", "abort_reason", "phase_reached"):
        if logged[key] != replayed[key]:
            out.append(f"{key}: logged {logged[key]!r}, replayed {replayed[key]!r}")
    for name, was in logged["metrics"].items():
        now = replayed["metrics"].get(name)
        if not _close(was, now):
            out.append(f"{name}: logged {was!r}, replayed {now!r}")
    if logged.get("realised") is not None:
        drawn, again = logged["realised"], replayed.get("realised") or {}
        for name, was in drawn.items():
            now = again.get(name)
            same = (
                _close(was, now)
                if isinstance(was, (int, float)) and not isinstance(was, bool)
                else was == now
            )
            if not same:
                out.append(f"drawn {name}: logged {was!r}, replayed {now!r}")
    return out


class _Filmer:
    """Frames of a rollout from the scene and/or eye-in-hand camera, side by side."""

    def __init__(self, model: Any, camera: str) -> None:
        import mujoco

        self.renderers = []
        if camera in ("scene", "both"):
            self.renderers.append((mujoco.Renderer(model, *_SCENE_SIZE), _SCENE_CAMERA))
        if camera in ("wrist", "both"):
            self.renderers.append((mujoco.Renderer(model, *_WRIST_SIZE), "wrist_cam"))
        self.frames: list[Any] = []

    def capture(self, data: Any) -> None:
        import numpy as np

        parts = []
        for renderer, name in self.renderers:
            renderer.update_scene(data, camera=name)
            parts.append(renderer.render().copy())
        self.frames.append(np.concatenate(parts, axis=1) if len(parts) > 1 else parts[0])

    def close(self) -> None:
        for renderer, _ in self.renderers:
            renderer.close()


def write_video(frames: list[Any], path_stem: Path, fps: int) -> VideoFile:
    """Write frames as MP4 (imageio-ffmpeg present) or an animated GIF; whole or not at all."""
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401 - its wheel carries the ffmpeg binary
    except ImportError:
        imageio = None
    if imageio is not None:
        path, fmt = path_stem.with_suffix(".mp4"), "mp4"
        tmp = path.with_name(f".{path.name}.part.mp4")
        writer = imageio.get_writer(str(tmp), fps=fps, codec="libx264", quality=7,
                                    macro_block_size=16, ffmpeg_log_level="error")  # fmt: skip
        try:
            for frame in frames:
                writer.append_data(frame)
        finally:
            writer.close()
    else:
        from PIL import Image

        path, fmt = path_stem.with_suffix(".gif"), "gif"
        tmp = path.with_name(f".{path.name}.part.gif")
        images = [Image.fromarray(f) for f in frames]
        images[0].save(tmp, save_all=True, append_images=images[1:],
                       duration=int(1000 / fps), loop=0)  # fmt: skip
    os.replace(tmp, path)
    return VideoFile(path, fmt, len(frames), fps)


def _trajectory_columns(env: Any) -> list[str]:
    from mpreg.sim.observation import PROPRIO_NAMES

    return ["step", "time_s", "phase", *PROPRIO_NAMES, *(f"action_{n}" for n in env.action_names)]


def write_trajectory(rows: list[list[Any]], columns: list[str], path: Path) -> Path:
    """The per-policy-step trajectory as CSV (time, EE pose, wrench, gripper, action, phase)."""
    tmp = path.with_name(f".{path.name}.part")
    with open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        w.writerows(rows)
    os.replace(tmp, path)
    return path


def filmed_rollout(
    policy: Any, env: Any, seed: int, camera: str | None
) -> tuple[Any, list[list[Any]], list[Any]]:
    """`sim_trial.rollout` with the trajectory (and frames) kept: one row per policy step,
    the state after the step and the action that produced it (the first row: after reset)."""
    import numpy as np

    from mpreg.sim.observation import PROPRIO_NAMES

    k = len(PROPRIO_NAMES)
    filmer = _Filmer(env.model, camera) if camera else None
    rows: list[list[Any]] = []
    try:
        obs, info = env.reset(seed=seed)
        policy.reset(seed=seed)
        nan = [math.nan] * len(env.action_names)
        rows.append([0, info["time_s"], info["phase"], *obs["state"][:k].tolist(), *nan])
        if filmer:
            filmer.capture(env.data)
        step = 0
        while True:
            action = np.asarray(policy.act(obs), dtype=float).reshape(-1)
            obs, _r, terminated, truncated, info = env.step(action)
            step += 1
            rows.append([step, info["time_s"], info["phase"], *obs["state"][:k].tolist(),
                         *action.tolist()])  # fmt: skip
            if filmer:
                filmer.capture(env.data)
            if terminated or truncated:
                return info["outcome"], rows, (filmer.frames if filmer else [])
    finally:
        if filmer:
            filmer.close()


def replay_trial(
    ledger: Any,
    trial_id: int,
    out_dir: str | Path,
    camera: str | None = "both",
    trajectory: bool = True,
    stem: str | None = None,
    unblind: bool = False,
) -> ReplayResult:
    """Re-simulate logged sim trial ``trial_id``, write its video and trajectory to
    ``out_dir``, and compare the replayed outcome with the logged one.

    Refuses (``MpregError``, one line) an unknown trial, a real-robot or rehearsal trial, an
    interrupted one, one without run parameters, and a checkpoint whose file is missing or
    whose sha256 is not the ledger's (checked before the file is loaded). A trial of a
    blinded study still running is refused unless ``unblind`` (a video shows its outcome).
    """
    from mpreg.analysis.browse import study_running
    from mpreg.runner.sim_trial import outcome_record, policy_for
    from mpreg.sim.env import EnvConfig, InsertionEnv

    if camera is not None and camera not in CAMERAS:
        raise MpregError(f"camera must be one of {', '.join(CAMERAS)}, not {camera!r}")
    trial = find_trial(ledger, trial_id)
    spec = replay_spec(ledger, trial)
    if not unblind and trial.get("protocol_id") is not None and study_running(ledger):
        raise MpregError(
            f"trial {trial_id} belongs to a blinded study that is still running: its replay "
            "shows the outcome (--unblind to look anyway)"
        )
    policy = policy_for(spec)  # sha256 against the ledger's before loading
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env = InsertionEnv(EnvConfig(**spec.env))
    try:
        outcome, rows, frames = filmed_rollout(policy, env, spec.seed, camera)
        columns = _trajectory_columns(env)
        fps = env.config.policy_hz
    finally:
        env.close()
    record = outcome_record(spec, outcome, "", "", runner="sim")  # what a run would append
    replayed = _logged_outcome({**record, "aborted": record["abort"]})
    logged = _logged_outcome(trial)
    result = ReplayResult(int(trial["id"]), logged, replayed, compare(logged, replayed))
    name = stem or f"trial-{int(trial['id'])}"
    if frames:
        result.video = write_video(frames, out / name, fps)
    if trajectory:
        result.trajectory = write_trajectory(rows, columns, out / f"{name}-trajectory.csv")
    return result


def default_video_dir(url: str | None) -> Path:
    """Where `mpreg run --record-video` keeps videos: ``videos/`` beside a SQLite ledger's
    file, else ``./videos``."""
    from mpreg.ledger.engine import resolve_url, sqlite_path

    path = sqlite_path(resolve_url(url)) if url else None
    return (path.parent if path is not None else Path.cwd()) / "videos"


def film_trials(
    ledger: Any, trial_ids: list[int], out_dir: str | Path, unblind: bool = False
) -> list[dict[str, Any]]:
    """Video and trajectory of each logged trial, by replaying it after the session (so the
    logged trials ran exactly as they would unfilmed); one summary per trial."""
    films = []
    for tid in trial_ids:
        result = replay_trial(ledger, tid, out_dir, unblind=unblind)
        films.append({"trial_id": tid, "video": str(result.video.path) if result.video else None,
                      "format": result.video.format if result.video else None,
                      "trajectory": str(result.trajectory), "reproduced": result.reproduced,
                      "differences": result.differences})  # fmt: skip
    return films
