"""The real-robot path rehearsed against the AUBO SIMULATOR (``runner.sim_aubo``).

The simulator answers the SDK calls from the MuJoCo cell; these tests check that it does so in
AUBO's conventions, that the real path against it and the sim runner give the same outcomes
for a deterministic scripted policy, and that rehearsal trials never pass for robot data. None
of it is evidence of how a real controller behaves.
"""

from __future__ import annotations

import io
import json
import math
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from mpreg.analysis.conformance import check
from mpreg.cli.main import app
from mpreg.ledger.errors import LedgerError
from mpreg.ledger.protocol import load_protocol, lock
from mpreg.ledger.schedule import store_schedule
from mpreg.ledger.store import Ledger
from mpreg.ledger.vocabulary import RUNNERS, SETTINGS
from mpreg.runner.aubo import REFERENCE_QUAT_WXYZ, REFERENCE_RPY, AuboBackend, rpy_to_matrix
from mpreg.runner.executors import SerialExecutor
from mpreg.runner.plan import Plan, TrialSpec
from mpreg.runner.rehearsal import (
    ScriptedStatePolicy,
    make_rehearsal_fn,
    measure_calibration,
    run_pair,
)
from mpreg.runner.session import run_plan
from mpreg.runner.sim_aubo import (
    PROTECTIVE_STOP,
    SimAuboCell,
    SimAuboRpcClient,
    SimCamera,
    is_sim_host,
)
from mpreg.sim.env import HOME_ROT, HOME_TCP
from mpreg.sim.spaces import make_action

from .conftest import fast_protocol_text, signal_in_second_rehearsal_trial


class StubPolicy:
    """TEST DOUBLE for a policy: a constant action (no network, no checkpoint)."""

    def __init__(self, dpos=(0.0, 0.0, 0.0), gripper: float = 0.0) -> None:
        self.action = make_action(dpos=dpos, gripper=gripper)

    def reset(self, seed=None) -> None:
        """A constant action has no episode state to clear."""

    def act(self, obs):
        return self.action.copy()


def _spec(i: int, condition: str = "seen", seed: int | None = None, **env) -> TrialSpec:
    return TrialSpec(index=i, setting="full", condition=condition,
                     seed=i if seed is None else seed, checkpoint_path="-",
                     checkpoint_sha256="0" * 64, checkpoint_id=1,
                     env={"obs_mode": "state", "condition": condition, **env})  # fmt: skip


# ---------------------------------------------------------------------- the SDK surface
def test_simulator_answers_the_sdk_in_aubo_conventions():
    cell = SimAuboCell()
    backend = AuboBackend("sim://aubo-i5", client_factory=lambda: SimAuboRpcClient(cell))
    backend.connect()
    check_ = backend.convention_check
    # MuJoCo's own Euler conversion gives AUBO's known answer (Rz Ry Rx, [w, x, y, z]).
    quat = backend.client.getMath().rpyToQuaternion(list(REFERENCE_RPY))
    assert np.allclose(quat, REFERENCE_QUAT_WXYZ, atol=1e-9)
    assert check_["quat_error"] < 1e-9
    assert check_["position_error_m"] < 1e-12 and check_["rotation_error_rad"] < 1e-6
    # The pose is the physics' TCP in the base frame: the sim's home, tool z down.
    p, r = backend.tcp_pose()
    assert np.allclose(p, HOME_TCP, atol=1e-6) and np.allclose(r, HOME_ROT, atol=1e-6)
    rpy = backend.client.getRobotInterface("sim_aubo_i5").getRobotState().getTcpPose()[3:]
    assert np.allclose(rpy_to_matrix(rpy), cell.env.data.site_xmat[cell.env._tcp].reshape(3, 3))
    # FK of other joint angles is the cell's kinematics, not the current pose.
    q = backend.joints() + np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    fk, code = backend.robot.getRobotAlgorithm().forwardKinematics(list(q))
    assert code == 0
    ang = 0.1  # the shoulder turns the TCP about the base z axis
    expect = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]]) @ p[:2]
    assert np.allclose(fk[:2], expect, atol=1e-9) and fk[2] == pytest.approx(p[2])
    assert backend.wrench().shape == (6,)

    # servoCartesian: one controller period per target; the impedance controller tracks it.
    t0 = cell.sim_time()
    backend.start_servo()
    for k in range(1, 51):
        backend.servo(p + np.array([0.0004 * min(k, 25), 0.0, 0.0]), r, soft=False)
    assert cell.sim_time() - t0 == pytest.approx(50 * 0.01)
    assert backend.tcp_pose()[0][0] - p[0] == pytest.approx(0.01, abs=1e-3)
    # The gripper output closes the sim fingers.
    open_ = cell.opening()
    backend.set_tool_output(0, True)
    for _ in range(30):
        backend.servo(*backend.tcp_pose())
    assert cell.opening() < open_ - 0.02
    backend.stop_servo()
    assert cell.sessions == [] and not cell.paced  # unpaced: no timing recorded
    backend.disconnect()


def test_paced_stream_reports_periods_and_missed_deadlines():
    clock = {"t": 100.0}
    cell = SimAuboCell(paced=True, wall_clock=lambda: clock["t"])
    client = SimAuboRpcClient(cell)
    mc = client.getRobotInterface("sim_aubo_i5").getMotionControl()
    mc.setServoMode(True)
    pose = cell.tcp_pose()
    # On time, a 15 ms stall (within the 20 ms lookahead), then a 45 ms one (beyond it).
    gaps = [0.01] * 5 + [0.025] + [0.01] * 5 + [0.055] + [0.01] * 4
    for gap in gaps:
        assert mc.servoCartesian(pose, 0, 0, 0.01, 0.02, 200) == 0
        clock["t"] += gap
    clock["t"] -= 0.2  # far ahead of the stream: the queue is full
    assert mc.servoCartesian(pose, 0, 0, 0.01, 0.02, 200) == 2
    mc.setServoMode(False)
    (s,) = cell.sessions
    assert s["targets"] == 16 and s["queue_full_replies"] == 1
    assert s["period_ms"]["p50"] == pytest.approx(10.0)
    assert s["period_ms"]["max"] == pytest.approx(55.0)
    assert s["missed_deadlines"] == 1  # the controller ran dry once, then restarted
    assert s["max_lateness_ms"] == pytest.approx(60.0)  # 15 + 45 ms behind its period


def test_real_path_stream_keeps_the_controller_rate():
    """The time the policy takes each step is absorbed by the loop's sleeps: the stream keeps
    100 Hz and never runs the (paced) controller dry."""
    clock = {"t": 0.0}

    def wall() -> float:
        return clock["t"]

    def sleep(s: float) -> None:
        clock["t"] += s

    class SlowPolicy(StubPolicy):
        def act(self, obs):
            clock["t"] += 0.004  # 4 ms of inference every policy step
            return super().act(obs)

    cell = SimAuboCell(paced=True, wall_clock=wall)
    fn = make_rehearsal_fn(cell, out=io.StringIO(), policy_loader=lambda s: SlowPolicy(),
                           sleep=sleep, clock=wall)  # fmt: skip
    fn(_spec(0, task_budget_s=3.0))
    fn.close()
    (s,) = cell.sessions
    assert s["targets"] == 300
    assert s["missed_deadlines"] == 0 and s["max_lateness_ms"] <= 4.5


def test_measured_calibration_moved_by_the_trial_offsets_is_the_cell(tmp_path):
    from mpreg.runner.operator import setup_instructions
    from mpreg.runner.real import Calibration
    from mpreg.runner.rehearsal import write_calibration

    cell = SimAuboCell()
    exact = Calibration.load(write_calibration(measure_calibration(cell), tmp_path / "c.json"))
    spec = _spec(0, "pose", seed=11)
    _lines, drawn = setup_instructions(spec)
    (src, syaw), (tgt, tyaw) = exact.socket_poses(drawn["strip_dx_m"], drawn["strip_dy_m"],
                                                  drawn["strip_yaw"])  # fmt: skip
    cell.place(spec.env, spec.seed)
    env = cell.env
    assert np.allclose(src, env.data.site_xpos[env._src_site], atol=1e-9)
    assert np.allclose(tgt, env.data.site_xpos[env._tgt_site], atol=1e-9)
    assert syaw == pytest.approx(env._strip_pose[2]) and tyaw == pytest.approx(syaw)
    noisy = measure_calibration(cell, error_m=0.002, error_rad=0.01, seed=3)
    d = np.subtract(noisy["target_socket"]["pos"], exact.target_pos)
    assert 0 < np.abs(d).max() < 0.01 and noisy["target_socket"]["yaw"] != 0.0
    g = env.geometry
    assert exact.gripper["closed_m"] == pytest.approx(2 * g.plug_half_y, abs=0.004)
    assert json.loads((tmp_path / "c.json").read_text())["measured_from"].startswith("simulator")


def test_camera_frames_come_from_the_wrist_camera():
    cell = SimAuboCell()
    cell.place({"condition": "seen", "obs_mode": "image", "image_size": 32}, 4)
    img = SimCamera(cell, (32, 32)).read()
    assert img.shape == (32, 32, 3) and img.dtype == np.uint8 and img.std() > 1.0
    assert np.array_equal(img, cell.env.render())


def test_image_policies_see_the_wrist_camera_through_the_capture_interface():
    class Recorder(StubPolicy):
        def __init__(self) -> None:
            super().__init__(dpos=(0.002, 0.0, 0.0))
            self.images: list[np.ndarray] = []

        def act(self, obs):
            self.images.append(obs["image"].copy())
            return super().act(obs)

    spec = _spec(3, obs_mode="image", image_size=32, task_budget_s=0.3)
    cell = SimAuboCell()
    on_robot, in_sim = Recorder(), Recorder()
    fn = make_rehearsal_fn(cell, out=io.StringIO(), policy_loader=lambda s: on_robot)
    fn.policy_loader(spec).cfg = type("Cfg", (), {"image_size": (32, 32)})()
    fn(spec)
    fn.close()
    from mpreg.runner.rehearsal import sim_twin

    sim_twin(spec, in_sim)
    assert len(on_robot.images) == len(in_sim.images) == 3
    assert on_robot.images[0].shape == (32, 32, 3)
    assert np.array_equal(on_robot.images[0], in_sim.images[0])  # same cell, same frame
    assert not np.array_equal(on_robot.images[0], on_robot.images[-1])  # the camera moved


# ---------------------------------------------------------------------- equivalence
@pytest.mark.slow
def test_scripted_policy_gives_identical_outcomes_on_both_paths():
    """The same deterministic policy and env seeds: sim runner and real path on the
    simulator agree trial by trial (success, abort, reason, phase)."""
    cell = SimAuboCell()
    out = io.StringIO()
    fn = make_rehearsal_fn(cell, out=out, policy_loader=lambda s: None)
    specs = [_spec(0), _spec(1, "pose"), _spec(2, "geometry")]
    cmp = run_pair(specs, fn, ScriptedStatePolicy.for_spec)
    fn.close()
    assert cmp.differing() == []
    assert sum(bool(a["success"]) for a, _ in cmp.pairs) >= 2  # the comparison has content
    gaps = []
    for sim, reh in cmp.pairs:
        assert sim["runner"] == "sim" and reh["runner"] == "rehearsal"
        # The same motion, not the same bits: the plug pose the policy sees is the tracker's
        # estimate on the real path (docs/real-robot.md, "Rehearsal"), so a tight insertion
        # can take a few seconds longer.
        assert reh["path_length"] == pytest.approx(sim["path_length"], rel=0.1)
        gaps.append(abs(reh["duration_s"] - sim["duration_s"]))
    assert max(gaps) < 6.0 and min(gaps) < 0.1
    summary = cmp.summary()
    assert summary["success_difference"]["covers_0"]
    assert "[scripted operator]" in out.getvalue()


def test_collision_is_a_protective_stop_and_the_operator_records_it(tmp_path):
    cell = SimAuboCell()
    fn = make_rehearsal_fn(cell, out=io.StringIO(),
                           policy_loader=lambda s: StubPolicy(dpos=(0.0, 0.0, -0.02)))  # fmt: skip
    lg = Ledger.init(f"sqlite:///{tmp_path}/l.db")
    ck = lg.register_checkpoint("0" * 64, "full", training_seed=0)
    spec = TrialSpec(index=0, setting="full", condition="seen", seed=5, checkpoint_path="-",
                     checkpoint_sha256="0" * 64, checkpoint_id=ck,
                     env={"obs_mode": "state", "condition": "seen", "force_limit_n": 500.0,
                          "task_budget_s": 4.0})  # fmt: skip
    run_plan(lg, Plan([spec]), SerialExecutor(), fn, runner="rehearsal")
    fn.close()
    (t,) = lg.trials()
    truth = cell.truth()
    assert truth["protective_stop"] == "collision_table" and truth["stopped"]
    assert t["aborted"] and t["abort_reason"] == "collision_table"
    real = json.loads(t["run_params"])["realised"]["real"]
    assert f"code {PROTECTIVE_STOP}" in real["error"]
    assert t["runner"] == "rehearsal" and t["operator"] == "scripted"


# ---------------------------------------------------------------------- never robot data
def _locked_ledger(path):
    url = f"sqlite:///{path}"
    with Ledger.init(url) as lg:
        locked = lock(lg, load_protocol(fast_protocol_text()))
        store_schedule(lg, locked.id, locked.protocol)
    return url


def test_check_treats_rehearsal_trials_as_outside_the_protocol(tmp_path):
    assert "rehearsal" in RUNNERS
    url = _locked_ledger(tmp_path / "l.db")
    with Ledger.open(url) as lg:
        ck = lg.register_checkpoint("1" * 64, "full", training_seed=0)
        pid = lg.latest_protocol()["id"]
        slot = lg.slots(pid)[0]
        base = {"setting": slot["setting"], "condition": slot["condition"],
                "seed": int(slot["trial_seed"]), "checkpoint_id": ck, "success": True,
                "abort": False, "phase_reached": "done", "runner": "rehearsal"}  # fmt: skip
        # a rehearsal trial never takes a study slot (issue 22): the ledger refuses it
        with pytest.raises(LedgerError, match="rehearsal trial cannot take a study slot"):
            lg.append_trial({**base, "protocol_id": pid, "slot_id": slot["id"]})
        lg.append_trial(base)
        devs = [d for d in check(lg) if d.kind == "rehearsal"]
        assert {d.severity for d in devs} == {"warning"}
        assert sorted(i for d in devs for i in d.trials) == [1]
        # The slot holds no trial of the protocol: its cell is short of trials.
        assert any(d.kind == "missing_trials" for d in check(lg))


def test_rehearse_command_runs_the_first_block_in_a_scratch_ledger(trained_study, tmp_path, capsys):
    study = tmp_path / "study.db"
    shutil.copy(trained_study["template"], study)
    study_url = f"sqlite:///{study}"
    with Ledger.open(study_url) as lg:
        from mpreg.ledger.protocol import locked_protocol

        locked = locked_protocol(lg)
        store_schedule(lg, locked.id, locked.protocol)
        first_block = min(s["block"] for s in lg.slots(locked.id))
        n_first = sum(1 for s in lg.slots(locked.id) if s["block"] == first_block)
    scratch = tmp_path / "rehearsal.db"
    res = CliRunner().invoke(
        app,
        ["rehearse", "--ledger", study_url, "--out", str(scratch), "--no-paced", "--limit", "2",
         "-f", "json"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["passed"] and summary["trials"] == 2 and summary["block"] == first_block
    assert summary["sim_runner"]["trials"] == 2 and n_first >= 2
    shown = res.stderr
    assert "PASS" in shown and "[scripted operator]" in shown
    for name, label in SETTINGS.items():  # blinded as on the robot
        assert f"setting {name}" not in shown and label.lower() not in shown.lower()
    # the default output, a table: the same pass/fail lines on stdout, none on stderr
    from mpreg.cli.common import DEFAULT_FORMAT
    from mpreg.cli.rehearse_cmd import emit_summary

    capsys.readouterr()
    emit_summary(DEFAULT_FORMAT, summary)
    table = capsys.readouterr()
    assert table.err == "" and table.out.startswith("rehearsal against the AUBO simulator: PASS")
    *lines, last = table.out.splitlines()
    assert lines == [ln for ln in shown.splitlines() if ln in set(lines)]  # as on stderr
    assert last == f"  rehearsal ledger {summary['ledger']}, block {first_block}"
    with Ledger.open(study_url) as lg:
        assert lg.count() == 0  # the study ledger is only read
    with Ledger.open(f"sqlite:///{scratch}") as lg:
        assert {t["runner"] for t in lg.trials()} == {"rehearsal"}
    calib = json.loads((tmp_path / "rehearsal-calibration.json").read_text())
    assert calib["measurement_error"]["position_m"] == pytest.approx(0.001)  # the default
    again = CliRunner().invoke(app, ["rehearse", "--ledger", study_url, "--out", str(scratch)])
    assert again.exit_code == 2 and "exists" in again.stderr
    bad = CliRunner().invoke(app, ["rehearse", "--ledger", study_url, "--out",
                                   str(tmp_path / "r2.db"), "--block", "99"])  # fmt: skip
    assert bad.exit_code == 2 and "no block 99" in bad.stderr and "\n" not in bad.stderr.strip()
    assert not (tmp_path / "r2.db").exists() and not (tmp_path / "r2-calibration.json").exists()

    # `mpreg run --runner real --robot sim` on the study's own ledger: refused before any
    # slot is claimed (its rehearsal trial took a study slot that never got its real trial)
    res = CliRunner().invoke(app, ["run", "--runner", "real", "--robot", "sim", "--limit", "1",
                                   "--ledger", study_url])  # fmt: skip
    assert res.exit_code == 2 and "mpreg rehearse" in res.stderr, res.output
    with Ledger.open(study_url) as lg:
        assert lg.count() == 0 and lg.slot_claims(lg.latest_protocol()["id"]) == []


def test_a_person_can_answer_the_prompts_against_the_simulator(tmp_path):
    answers = iter(["", "f", "grasp", "looked fine"])  # reset, outcome, phase, note
    out = io.StringIO()
    fn = make_rehearsal_fn(SimAuboCell(), interactive=True, input_fn=lambda _p: next(answers),
                           out=out, operator="op-r",
                           policy_loader=lambda s: StubPolicy())  # fmt: skip
    rec = fn(_spec(0, task_budget_s=0.2))
    fn.close()
    assert (rec["success"], rec["abort"], rec["phase_reached"]) == (False, False, "grasp")
    assert rec["note"] == "looked fine" and rec["operator"] == "op-r"
    assert rec["runner"] == "rehearsal" and next(answers, None) is None
    assert "[scripted operator]" not in out.getvalue()


def test_sim_host_names():
    assert is_sim_host("sim") and is_sim_host("sim://aubo") and is_sim_host(" SIM ")
    assert not is_sim_host("192.168.0.50") and not is_sim_host("simhost.lab")


# ---------------------------------------------------------------------- the scratch ledger
def test_check_of_a_rehearsal_ledger_reports_no_interruption(study_ledger, tmp_path):
    """Every slot a completed rehearsal ran was claimed, started and logged (as a rehearsal):
    `replicate check` must not call it started but never logged."""
    from mpreg.runner.rehearsal import rehearse

    scratch = f"sqlite:///{tmp_path / 'rehearsal.db'}"
    res = rehearse(study_ledger, scratch, limit=2, compare_sim=False,
                   out=io.StringIO())  # fmt: skip
    assert res.passed and len(res.trials) == 2
    with Ledger.open(scratch) as lg:
        pid = lg.latest_protocol()["id"]
        assert sorted(lg.slot_start_counts(pid).values()) == [1, 1]  # the rehearsal's starts
        devs = check(lg)
    assert not [d for d in devs if d.kind == "interruption"], devs
    (held,) = [d for d in devs if d.kind == "rehearsal"]
    assert held.severity == "violation" and held.trials == tuple(t["id"] for t in res.trials)


@pytest.mark.parametrize(
    ("how", "code", "logged", "message"),
    [
        ("SIGTERM", 143, 1, "stopped by SIGTERM; the trials in flight were abandoned"),
        ("SIGINT", 130, 2, "stopped by Ctrl-C after logging the trials in flight"),
    ],
)
def test_a_signal_stops_the_rehearsal_like_the_study_runner(
    study_ledger, tmp_path, monkeypatch, how, code, logged, message
):
    """A real SIGTERM / Ctrl-C during the second trial: no further slot starts, no sim-runner
    comparison runs, and `mpreg rehearse` exits as `mpreg run` does (143 / 130), keeping the
    trials it logged in the scratch ledger."""
    import signal

    resets = signal_in_second_rehearsal_trial(monkeypatch, getattr(signal, how))
    scratch = tmp_path / "rehearsal.db"
    study = study_ledger
    res = CliRunner().invoke(app, ["rehearse", "--ledger", study, "--out", str(scratch),
                                   "--no-paced", "--limit", "4", "-f", "json"])  # fmt: skip
    assert res.exit_code == code, res.output
    assert message in res.stderr and "Traceback" not in res.output
    summary = json.loads(res.stdout)
    assert summary["trials"] == logged and not summary["passed"] and "sim_runner" not in summary
    assert summary["terminated"] is (how == "SIGTERM") and summary["stopped_early"] is True
    assert len(resets) == 2  # no slot after the signal was handed out
    with Ledger.open(f"sqlite:///{scratch}") as lg:  # the scratch ledger keeps what was logged
        pid = lg.latest_protocol()["id"]
        assert lg.count() == logged and lg.verify().ok
        assert sorted(lg.slot_start_counts(pid)) == sorted(resets)
        assert len(lg.pending_slots(pid)) == len(lg.slots(pid)) - logged
