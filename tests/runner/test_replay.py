"""`mpreg replay`: a logged sim trial re-simulated from the ledger, filmed, and checked."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.ledger.store import Ledger

runner = CliRunner()
COPIED = ("setting", "condition", "seed", "checkpoint_id", "success", "abort_reason",
          "phase_reached", "run_params", "executed_jerk_rms", "log_dimensionless_jerk",
          "sc_exponent", "sc_r2", "peak_contact_force", "mean_contact_force", "duration_s",
          "path_length")  # fmt: skip


def _run_two(url: str, *extra: str) -> list[dict]:
    res = runner.invoke(app, ["run", "--executor", "serial", "--limit", "2", "-q", *extra,
                              "--ledger", url])  # fmt: skip
    assert res.exit_code == 0, res.output
    with Ledger.open(url) as lg:
        return lg.trials()


def _append_like(url: str, trial: dict, **changes) -> int:
    """Append a copy of a logged trial (no slot) with some fields changed; its id."""
    rec = {k: trial[k] for k in COPIED}
    rec["abort"] = bool(trial["aborted"])
    rec["runner"] = "sim"
    rec.update(changes)
    with Ledger.open(url) as lg:
        return int(lg.append_trial(rec)["id"])


def test_replay_reproduces_a_logged_trial_with_video_and_trajectory(study_ledger, tmp_path):
    import imageio.v3 as iio

    trial = _run_two(study_ledger)[0]
    out = tmp_path / "replay"
    # the smoke protocol is blinded and its schedule unfinished: a replay shows an outcome
    refused = runner.invoke(app, ["replay", str(trial["id"]), "--out", str(out),
                                  "--ledger", study_ledger])  # fmt: skip
    assert refused.exit_code == 2 and "blinded study" in refused.stderr and not out.exists()
    res = runner.invoke(app, ["replay", str(trial["id"]), "--out", str(out), "--unblind",
                              "-f", "json", "--ledger", study_ledger])  # fmt: skip
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["reproduced"] is True and doc["differences"] == []
    assert doc["replayed"]["success"] == bool(trial["success"])
    assert doc["replayed"]["phase_reached"] == trial["phase_reached"]
    assert doc["replayed"]["metrics"]["duration_s"] == trial["duration_s"]
    # the video: MP4 (imageio-ffmpeg is installed), scene and wrist cameras side by side
    assert doc["video"]["format"] == "mp4" and doc["video"]["path"].endswith(".mp4")
    frames = iio.imread(doc["video"]["path"], index=None)
    assert frames.shape[1:] == (336, 448 + 336, 3)
    rows = list(csv.DictReader(open(doc["trajectory"])))
    assert frames.shape[0] == doc["video"]["frames"] == len(rows)
    first = frames[0].astype(float)
    assert first.std() > 10  # a rendered scene, not a blank frame
    assert abs(first[:, :448].mean() - first[:, 448:].mean()) > 1  # two different cameras
    # the trajectory ends where the logged trial ended
    assert float(rows[-1]["time_s"]) == trial["duration_s"]
    assert rows[-1]["phase"] == trial["phase_reached"]
    assert np.isnan(float(rows[0]["action_gripper"]))  # the reset row: no action yet
    assert np.isfinite([float(v) for k, v in rows[-1].items() if k.startswith("action_")]).all()
    assert {"ee_x", "wrench_fz", "gripper_opening"} <= rows[0].keys()
    assert not list(out.glob(".*part*"))  # nothing half-written left behind


def test_replay_says_plainly_when_the_logged_outcome_differs(study_ledger, tmp_path):
    trial = _run_two(study_ledger)[0]
    tid = _append_like(study_ledger, trial, executed_jerk_rms=trial["executed_jerk_rms"] * 1.1,
                       phase_reached="done" if trial["phase_reached"] != "done" else "start",
                       success=False)  # fmt: skip
    res = runner.invoke(app, ["replay", str(tid), "--out", str(tmp_path / "r"), "--no-video",
                              "-f", "json", "--ledger", study_ledger])  # fmt: skip
    assert res.exit_code == 1
    doc = json.loads(res.stdout)
    assert doc["reproduced"] is False
    kinds = {d.split(":")[0] for d in doc["differences"]}
    assert {"executed_jerk_rms", "phase_reached"} <= kinds
    assert "NOT reproduced" in res.stderr and "executed_jerk_rms" in res.stderr
    # the default output is a table: each compared field logged vs replayed, the differing
    # ones marked; the diagnostics stay on stderr
    tb = runner.invoke(app, ["replay", str(tid), "--out", str(tmp_path / "t"), "--no-video",
                             "--ledger", study_ledger], env={"COLUMNS": "160"})  # fmt: skip
    assert tb.exit_code == 1 and not tb.stdout.lstrip().startswith("{")
    assert f"trial {tid}: NOT reproduced" in tb.stdout and "NOT reproduced:" in tb.stderr
    marked = {ln.split("│")[1].strip() for ln in tb.stdout.splitlines()
              if ln.count("│") == 5 and ln.split("│")[4].strip() == "yes"}  # fmt: skip
    assert {"executed_jerk_rms", "phase_reached"} <= marked <= kinds | {"success"}
    assert f"trajectory: {tmp_path / 't'}" in tb.stdout and "video:" not in tb.stdout


def test_replay_refusals_are_one_line(study_ledger, tmp_path):
    trial = _run_two(study_ledger)[0]
    with Ledger.open(study_ledger) as lg:
        ck = lg.checkpoint(int(trial["checkpoint_id"]))
        copy = tmp_path / "copy.pt"
        shutil.copy(ck["path"], copy)
        wrong = lg.register_checkpoint("b" * 64, trial["setting"], path=str(copy))
        gone = lg.register_checkpoint("c" * 64, trial["setting"], path=str(tmp_path / "no.pt"))
    real = _append_like(study_ledger, trial, runner="real")
    rehearsal = _append_like(study_ledger, trial, runner="rehearsal")
    bad_sha = _append_like(study_ledger, trial, checkpoint_id=wrong)
    missing = _append_like(study_ledger, trial, checkpoint_id=gone)
    cases = {
        "9999": "no trial 9999",
        str(real): "real robot",
        str(rehearsal): "rehearsal",
        str(bad_sha): "the ledger expects bbbbbbbbbbbb",
        str(missing): "checkpoint file not found",
    }
    for tid, says in cases.items():
        out = tmp_path / f"out-{tid}"
        res = runner.invoke(app, ["replay", tid, "--out", str(out), "--ledger", study_ledger])
        assert res.exit_code == 2, (tid, res.output)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and says in lines[0], (tid, res.stderr)
        assert "Traceback" not in res.output and not out.exists()


def test_without_ffmpeg_the_video_is_an_animated_gif(tmp_path, monkeypatch):
    import sys

    from PIL import Image

    from mpreg.runner.replay import write_video

    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import fails: no encoder
    frames = [np.full((32, 48, 3), 40 * i, dtype=np.uint8) for i in range(4)]
    video = write_video(frames, tmp_path / "v", fps=10)
    assert video.format == "gif" and video.path.suffix == ".gif" and video.frames == 4
    with Image.open(video.path) as im:
        assert im.n_frames == 4 and im.size == (48, 32)


def test_record_video_films_the_first_trials_and_changes_no_outcome(study_ledger, tmp_path):
    import imageio.v3 as iio

    plain = tmp_path / "plain.db"
    shutil.copy(study_ledger.removeprefix("sqlite:///"), plain)
    refused = runner.invoke(app, ["run", "--limit", "2", "-q", "--record-video", "1",
                                  "--ledger", study_ledger])  # fmt: skip
    assert refused.exit_code == 2 and "--unblind" in refused.stderr
    videos = tmp_path / "videos"
    res = runner.invoke(app, ["run", "--executor", "serial", "--limit", "2", "-q", "--unblind",
                              "--record-video", "1", "--video-dir", str(videos), "-f", "json",
                              "--ledger", study_ledger])  # fmt: skip
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    filmed = _outcomes(study_ledger)
    assert len(filmed) == 2 and [f["trial_id"] for f in doc["videos"]] == [1]
    assert doc["videos"][0]["reproduced"] is True
    assert sorted(p.name for p in videos.iterdir()) == ["trial-1-trajectory.csv", "trial-1.mp4"]
    assert iio.imread(videos / "trial-1.mp4", index=None).shape[0] > 1
    _run_two(f"sqlite:///{plain}", "--unblind")
    assert _outcomes(f"sqlite:///{plain}") == filmed  # same outcomes with and without filming


def _outcomes(url: str) -> list[tuple]:
    from mpreg.ledger.vocabulary import METRICS

    keys = ("setting", "condition", "seed", "success", "aborted", "abort_reason",
            "phase_reached", "slot_id", *METRICS)  # fmt: skip
    with Ledger.open(url) as lg:
        return [tuple(t[k] for k in keys) for t in lg.trials()]


class _Recorder:
    """A fixed open-loop controller that keeps every image observation it is shown."""

    def __init__(self) -> None:
        self.images: list[np.ndarray] = []

    def reset(self, seed: int) -> None:
        self.images.clear()

    def act(self, obs: dict) -> np.ndarray:
        self.images.append(obs["image"].copy())
        a = np.zeros(11)
        a[2], a[3], a[7] = -0.004, 1.0, 1.0  # down, identity rotation (6-D), open, stiff
        return a


def test_filming_leaves_the_policys_image_observations_untouched():
    """Image mode: the replay's own renderers share the model with the env's observation
    renderer; the policy sees the same pixels and the episode ends the same with or without."""
    from mpreg.runner.replay import filmed_rollout
    from mpreg.sim.env import EnvConfig, InsertionEnv

    runs = []
    for camera in (None, "both"):
        env = InsertionEnv(EnvConfig(obs_mode="image", image_size=32, task_budget_s=0.6))
        rec = _Recorder()
        outcome, rows, frames = filmed_rollout(rec, env, seed=7, camera=camera)
        env.close()
        runs.append((outcome, rows, rec.images, frames))
    (o1, r1, i1, f1), (o2, r2, i2, f2) = runs
    assert not f1 and len(f2) == len(r2) == len(i2) + 1
    assert len(i1) == len(i2) > 1 and all(np.array_equal(a, b) for a, b in zip(i1, i2, strict=True))
    assert i1[0].std() > 0 and not np.array_equal(i1[0], i1[-1])  # real, changing pixels
    assert o1.metrics == o2.metrics and o1.phase_reached == o2.phase_reached
    traj1, traj2 = (np.array([row[3:] for row in r], dtype=float) for r in (r1, r2))
    assert np.array_equal(traj1, traj2, equal_nan=True)  # the reset row has no action (NaN)
