"""Demonstrations that show recovery (issue 23 item 1): DART-style executed disturbances.

Real MuJoCo throughout: the recovery demonstrator under `Disturbance(1)` records its own
commands as labels (never the disturbance), visits the pin resting beside the target bore and
recovers (lift, re-align, re-descend), every recorded episode succeeds under the unchanged
success criteria, recording is deterministic, and `mpreg demos record --disturbance 1`
reproduces the shipped `seen-recovery-n15-seed0` bytes.
"""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pytest
from typer.testing import CliRunner

from mpreg.ledger.protocol import load_protocol
from mpreg.ledger.version import library_versions
from mpreg.sim.demos import (
    BIT_IDENTICAL,
    WITHIN_TOLERANCE,
    compare_demos,
    load_demos,
    machine_family,
    record_demos,
    shipped_demos,
    shipped_for_recipe,
)
from mpreg.sim.env import EnvConfig
from mpreg.sim.scripted_recovery import (
    Disturbance,
    DisturbanceState,
    RecoveryDemonstrator,
    run_disturbed_episode,
)

NAME = "seen-recovery-n15-seed0"


@pytest.fixture(scope="module")
def shipped():
    (s,) = [s for s in shipped_demos() if s.name == NAME]
    return s


@pytest.fixture(scope="module")
def episode(seen_env):
    """Episode seed 0 of the shipped recipe, with its per-step trace."""
    trace: list[dict] = []
    demo = RecoveryDemonstrator(0, policy_hz=seen_env.config.policy_hz)
    out = run_disturbed_episode(seen_env, 0, Disturbance(1.0), demo, record=True, trace=trace)
    return (*out, trace, demo)


def test_labels_are_the_demonstrators_commands_never_the_disturbance(episode):
    outcome, states, labels, _, trace, _ = episode
    lab = np.asarray(labels)
    exe = np.asarray([t["executed"] for t in trace])
    assert np.array_equal(lab, np.asarray([t["label"] for t in trace]))
    # What was executed differs from the label by exactly the disturbance stream of the seed
    # (regenerated here from its own generator), and only in the translation entries.
    dist = DisturbanceState.start(Disturbance(1.0), 0)
    d = np.asarray([dist.sample(t["stage"], t["insert_attempt"]) for t in trace])
    assert np.allclose(exe[:, :3] - lab[:, :3], d, atol=1e-8, rtol=0)
    assert np.array_equal(exe[:, 3:], lab[:, 3:])
    assert (np.abs(d).max(axis=1) > 0).mean() > 0.99
    # The 3-5 mm shove at the first insertion is in the executed motion, not in the labels.
    shove = [i for i, t in enumerate(trace) if t["stage"] == "insert"][:2]
    assert np.linalg.norm(d[shove, :2].sum(axis=0)) > 0.0025
    assert np.abs(lab[shove, :2]).max() < 0.001
    assert outcome.success


def test_the_recording_visits_beside_the_bore_and_recovers(episode, seen_env):
    outcome, _, labels, _, trace, demo = episode
    g = seen_env.geometry
    beside = [
        i
        for i, t in enumerate(trace)
        if t["depth_m"] <= 0.0005  # the tip is not in the bore ...
        and t["tip_z"] - t["strip_top"] < 0.0005  # ... but down at the rim: on the strip
        and t["lateral_m"] > g.bore_half - g.pin_radius + 0.0015  # off axis beyond the clearance
        and t["wrist_force_n"] > 0.3  # pressing
    ]
    assert beside, "the recording never rests the pin beside the bore"
    after = trace[beside[-1] + 1 :]
    stages = [t["stage"] for t in after]
    # the correction: lift (labels go up), re-align, descend again, then seated
    lift = [t for t in after if t["stage"] == "recover_lift"]
    assert lift and all(t["label"][2] > 0 for t in lift)
    assert "align" in stages and stages[-1] == "insert"
    assert stages.index("align") < len(stages) - 1 - stages[::-1].index("insert")
    assert demo.recoveries >= 1 and outcome.success and outcome.phase_reached == "done"
    # the lateral error is corrected while lifted, not pushed through while pressing
    assert after[-1]["lateral_m"] < g.bore_half - g.pin_radius + 0.0005


def test_the_disturbance_level_is_validated_and_level_zero_is_undisturbed(seen_env, tmp_path):
    from mpreg.cli.main import app

    with pytest.raises(ValueError):
        Disturbance(-1.0)
    out = tmp_path / "neg"
    res = CliRunner().invoke(app, ["demos", "record", "--n", "1", "--disturbance", "-1",
                                   "--out", str(out), "-q"])  # fmt: skip
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.exit_code == 2 and len(lines) == 1 and "disturbance level" in lines[0]
    assert not out.exists() and "Traceback" not in res.output
    trace: list[dict] = []
    out, *_ = run_disturbed_episode(seen_env, 3, Disturbance(0.0), trace=trace)
    assert all(np.array_equal(t["executed"], t["label"]) for t in trace)
    assert out.success


@pytest.fixture(scope="module")
def recorded(shipped, tmp_path_factory):
    """The shipped recipe recorded here through the CLI: (stdout, stderr, dataset)."""
    from mpreg.cli.main import app

    out = tmp_path_factory.mktemp("rec") / "demos"
    r = shipped.recipe
    args = ["demos", "record", "--n", str(r["n"]), "--seed", str(r["seed"]),
            "--condition", r["condition"], "--obs-mode", r["obs_mode"],
            "--disturbance", str(r["disturbance"]), "--out", str(out), "--no-progress"]  # fmt: skip
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    return res.stdout, res.stderr, load_demos(out)


@pytest.mark.slow
def test_demos_record_with_disturbance_reproduces_the_shipped_bytes(shipped, recorded):
    stdout, stderr, ds = recorded
    man = shipped.manifest
    assert man["command"] == (
        "mpreg demos record --n 15 --seed 0 --condition seen --obs-mode state "
        "--disturbance 1 --out DIR"
    )
    assert shipped_for_recipe(15, 0, disturbance=1.0) == shipped
    assert shipped_for_recipe(15, 0, disturbance=0.5) is None
    cmp = compare_demos(ds, load_demos(shipped.path))
    fam = ("vendor", "family", "numpy_simd")
    same_family = {k: machine_family().get(k) for k in fam} == {k: man["cpu"].get(k) for k in fam}
    libs = ("numpy", "mujoco", "libc")
    if same_family and all(library_versions()[k] == man["libraries"].get(k) for k in libs):
        assert cmp.status == BIT_IDENTICAL and ds.sha256 == shipped.sha256
    else:
        assert cmp.status in (BIT_IDENTICAL, WITHIN_TOLERANCE), cmp.line()
    assert stdout.strip() == ds.sha256
    assert f"compared with the shipped data/demos/{NAME}" in stderr
    from mpreg.cli.main import app

    info = CliRunner().invoke(app, ["demos", "info", str(shipped.path), "-f", "json"])
    doc = json.loads(info.stdout)
    assert doc["demonstrator"] == "recovery" and doc["disturbance_level"] == 1.0
    assert doc["dataset_sha256"] == shipped.sha256


@pytest.mark.slow
def test_every_demonstration_succeeds_under_the_unchanged_criteria(shipped, recorded):
    _, _, ds = recorded
    meta = load_demos(shipped.path).meta
    assert meta["demonstrator"] == "recovery" and meta["disturbance"]["level"] == 1.0
    assert len(meta["attempts"]) == 15 and all(a["success"] for a in meta["attempts"])
    assert ds.meta["attempts"] == meta["attempts"]
    assert sum(r >= 1 for r in meta["episode_recoveries"]) >= 10  # most episodes recover
    crit = ("task_budget_s", "seat_tolerance_m", "dwell_s", "force_limit_n")
    default = asdict(EnvConfig())
    assert {k: meta["env_config"][k] for k in crit} == {k: default[k] for k in crit}
    proto = load_protocol("data/protocols/recovery-cpu.toml")
    assert proto.design.demos_sha256 == shipped.sha256
    assert {k: v for k, v in proto.env_criteria().items() if k in crit} == {
        k: default[k] for k in crit
    }


@pytest.mark.slow
def test_recording_is_deterministic(tmp_path, recorded):
    _, _, full = recorded
    a = record_demos(tmp_path / "a", n=1, seed=0, disturbance=1.0)
    b = record_demos(tmp_path / "b", n=1, seed=0, disturbance=1.0)
    assert a.sha256 == b.sha256
    x, y, z = a.episodes[0], b.episodes[0], full.episodes[0]
    assert all(np.array_equal(x[k], y[k]) and np.array_equal(x[k], z[k]) for k in x)
    # and another level is another dataset
    c = record_demos(tmp_path / "c", n=1, seed=0, disturbance=0.5)
    assert c.sha256 != a.sha256
