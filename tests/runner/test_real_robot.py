"""Real-robot runner: the AUBO backend against a FAKE SDK client, the operator flow scripted.

We have no AUBO controller: ``FakeAuboRpcClient`` only has the SDK's method names. These
tests show the runner's own logic (connection check, streaming, aborts, what gets logged),
not how a real controller behaves.
"""

from __future__ import annotations

import io
import json
import re
import sys

import numpy as np
import pytest

from mpreg.ledger.errors import MpregError
from mpreg.ledger.store import Ledger
from mpreg.ledger.vocabulary import METRICS, SETTINGS
from mpreg.runner.aubo import (
    REFERENCE_QUAT_WXYZ,
    REFERENCE_RPY,
    AuboBackend,
    matrix_to_quat_wxyz,
    matrix_to_rpy,
    rpy_to_matrix,
)
from mpreg.runner.executors import SerialExecutor
from mpreg.runner.fake_aubo import FakeAuboRpcClient
from mpreg.runner.plan import Plan, TrialSpec
from mpreg.runner.real import make_real_trial_fn
from mpreg.runner.session import run_plan
from mpreg.sim.spaces import make_action

from .conftest import scripted

HOST = "192.168.0.50"


class StubPolicy:
    """TEST DOUBLE for a policy: a constant action (no network, no checkpoint)."""

    def __init__(self, dpos=(0.0, 0.0, 0.0), gripper: float = 0.0) -> None:
        self.action = make_action(dpos=dpos, gripper=gripper)
        self.seeds: list[int | None] = []
        self.observations: list[dict] = []

    def reset(self, seed=None) -> None:
        self.seeds.append(seed)

    def act(self, obs):
        self.observations.append(obs)
        return self.action.copy()


@pytest.fixture
def ledger(tmp_path):
    lg = Ledger.init(f"sqlite:///{tmp_path}/l.db")
    yield lg
    lg.close()


@pytest.fixture
def calibration(tmp_path):
    path = tmp_path / "cell.json"
    path.write_text(json.dumps({
        "source_socket": {"pos": [0.50, -0.05, 0.02], "yaw": 0.0},
        "target_socket": {"pos": [0.50, 0.05, 0.02], "yaw": 0.0},
        "gripper": {"output": 1, "open_m": 0.04, "closed_m": 0.018},
    }))  # fmt: skip
    return str(path)


def _specs(ledger, n, env=None, blinded_codes=True):
    ck = ledger.register_checkpoint("b" * 64, "full", training_seed=0, path="/nowhere/full.pt")
    settings = ["full", "full", "full"]
    conds = ["seen", "pose", "lighting"]
    return [
        TrialSpec(index=i, setting=settings[i % 3], condition=conds[i % 3], seed=100 + i,
                  checkpoint_path="/nowhere/full.pt", checkpoint_sha256="b" * 64,
                  checkpoint_id=ck, blind_code=f"K{i + 7}" if blinded_codes else None,
                  env=dict(env or {"obs_mode": "state"}), run_params={"observation": "state"})
        for i in range(n)
    ]  # fmt: skip


# ---------------------------------------------------------------------- backend
def test_rpy_convention_matches_aubo_known_answer():
    q = matrix_to_quat_wxyz(rpy_to_matrix(REFERENCE_RPY))
    assert np.allclose(q, REFERENCE_QUAT_WXYZ, atol=1e-9)
    rpy = np.array([0.3, -0.7, 2.5])
    assert np.allclose(matrix_to_rpy(rpy_to_matrix(rpy)), rpy)


def test_backend_connects_logs_in_checks_pose_and_streams():
    fake = FakeAuboRpcClient()
    backend = AuboBackend(HOST, client_factory=lambda: fake).connect()
    names = fake.names()
    assert ("connect", (HOST, 30004)) in fake.calls
    assert names.index("connect") < names.index("login") < names.index("getRobotInterface")
    assert "rpyToQuaternion" in names and "forwardKinematics" in names
    assert fake.speed_fraction == backend.config.speed_fraction
    check = backend.convention_check
    assert check["quat_error"] < 1e-9 and check["position_error_m"] == 0.0
    backend.start_servo()
    assert fake.servo_mode
    p, r = backend.tcp_pose()
    backend.servo(p + [0.01, 0.0, 0.0], r, soft=True)
    call = [c for c in fake.calls if c[0] == "servoCartesian"][-1]
    pose, a, v, t, lookahead, gain = call[1]
    assert t == pytest.approx(1.0 / backend.config.control_hz)
    assert gain == backend.config.soft_gain
    assert np.allclose(backend.tcp_pose()[0], p + [0.01, 0, 0])
    assert np.allclose(backend.tcp_pose()[1], r)
    backend.stop_servo()
    backend.disconnect()
    assert not fake.servo_mode and fake.names()[-2:] == ["logout", "disconnect"]


def test_backend_refuses_another_rotation_convention():
    fake = FakeAuboRpcClient(rpy_convention="xyz")
    with pytest.raises(MpregError, match="RPY convention"):
        AuboBackend(HOST, client_factory=lambda: fake).connect()
    assert "disconnect" in fake.names()


def test_backend_refuses_tcp_pose_that_disagrees_with_fk():
    fake = FakeAuboRpcClient()
    algo = fake.getRobotInterface("rob1").getRobotAlgorithm()
    algo.forwardKinematics = lambda q: ([0.42, 0.0, 0.32, np.pi, 0.0, 0.0], 0)  # flange, 10 cm
    with pytest.raises(MpregError, match="forwardKinematics"):
        AuboBackend(HOST, client_factory=lambda: fake).connect()


def test_missing_sdk_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyaubo_sdk", None)  # import fails, installed or not
    with pytest.raises(MpregError, match=re.escape("pip install 'mpreg[aubo]'")):
        AuboBackend(HOST).connect()


def test_unreachable_robot_is_one_line_error_and_nothing_logged(ledger):
    specs = _specs(ledger, 1)
    with pytest.raises(MpregError) as err:
        fn = make_real_trial_fn(HOST, client_factory=lambda: FakeAuboRpcClient(unreachable=True),
                                input_fn=scripted([]))  # fmt: skip
        run_plan(ledger, Plan(specs, blinded=True), SerialExecutor(), fn, runner="real")
    msg = str(err.value)
    assert msg.startswith(f"cannot reach the AUBO controller at {HOST}:30004: ")
    assert "\n" not in msg
    assert ledger.count() == 0


# ---------------------------------------------------------------------- rollouts on the fake
def _real_fn(fake, calibration, answers, policy, out):
    return make_real_trial_fn(
        HOST, manual=False, blinded=True, input_fn=scripted(answers),
        client_factory=lambda: fake, operator="op-a", calibration=calibration,
        policy_loader=lambda spec: policy, out=out, sleep=lambda s: None,
    )  # fmt: skip


def test_force_limit_aborts_and_stops_the_robot(ledger, calibration):
    def wrench(c):  # contact below z = 0.20 m: 100 N, over the 60 N limit
        return [0.0, 0.0, 100.0 if c.pose[2] < 0.20 else 0.0, 0.0, 0.0, 0.0]

    fake = FakeAuboRpcClient(wrench=wrench)
    policy = StubPolicy(dpos=(0.0, 0.0, -0.005))
    out = io.StringIO()
    fn = _real_fn(fake, calibration, ["", "", "pressed into the table"], policy, out)
    spec = _specs(ledger, 1, env={"obs_mode": "state", "force_limit_n": 60.0})[0]
    summary = run_plan(ledger, Plan([spec], blinded=True), SerialExecutor(), fn, runner="real")
    assert summary.logged == 1
    (trial,) = ledger.trials()
    assert trial["aborted"] and not trial["success"]
    assert trial["abort_reason"] == "force_limit"
    assert trial["note"] == "pressed into the table" and trial["operator"] == "op-a"
    assert trial["runner"] == "real"
    assert fake.stopped == 1 and "stopLine" in fake.names()
    assert not fake.servo_mode
    assert fake.pose[2] < 0.20 and fake.pose[2] > 0.19  # stopped on the first tick over the limit
    assert "ABORTED" in out.getvalue() and "force_limit" in out.getvalue()
    assert trial["path_length"] == pytest.approx(0.22 - fake.pose[2], abs=1e-9)
    assert trial["duration_s"] is not None and trial["peak_contact_force"] is None
    fn.close()


def test_policy_rollout_streams_at_controller_rate_and_logs_operator_outcome(ledger, calibration):
    fake = FakeAuboRpcClient()
    policy = StubPolicy(dpos=(0.002, 0.001, 0.0), gripper=1.0)
    out = io.StringIO()
    fn = _real_fn(fake, calibration, ["", "f", "grasp", ""], policy, out)
    spec = _specs(ledger, 1, env={"obs_mode": "state", "task_budget_s": 0.5})[0]
    run_plan(ledger, Plan([spec], blinded=True), SerialExecutor(), fn, runner="real")
    (trial,) = ledger.trials()
    assert not trial["success"] and not trial["aborted"] and trial["phase_reached"] == "grasp"
    assert trial["note"] is None
    targets = fake.servo_targets
    assert len(targets) == 50  # 0.5 s at 100 Hz: 5 policy steps x 10 interpolated targets
    assert len(policy.observations) == 5 and policy.seeds == [spec.seed]
    step = np.diff(np.asarray(targets)[:, :3], axis=0)
    assert np.allclose(step, [0.0002, 0.0001, 0.0])  # each 10 Hz action spread over 10 ticks
    state = policy.observations[0]["state"]
    assert state.shape == (35,)  # proprio 16 + privileged 19 (sockets from the calibration)
    assert state[15] == pytest.approx(0.04)  # gripper open before the first close
    assert policy.observations[-1]["state"][15] == pytest.approx(0.018)
    assert fake.tool_outputs == {1: True}
    assert trial["duration_s"] == pytest.approx(0.5)
    assert trial["path_length"] == pytest.approx(50 * np.hypot(0.0002, 0.0001), rel=1e-6)
    assert trial["executed_jerk_rms"] is not None
    assert fake.stopped == 0 and not fake.servo_mode
    realised = json.loads(trial["run_params"])["realised"]
    assert realised["real"]["ticks"] == 50 and realised["manual"] is False
    fn.close()


def test_workspace_box_aborts(ledger, calibration):
    fake = FakeAuboRpcClient()
    fn = _real_fn(fake, calibration, ["", "", ""], StubPolicy(dpos=(0.0, 0.0, 0.02)),
                  io.StringIO())  # fmt: skip
    spec = _specs(ledger, 1, env={"obs_mode": "state", "workspace_high": [0.85, 0.45, 0.25]})[0]
    run_plan(ledger, Plan([spec]), SerialExecutor(), fn, runner="real")
    (trial,) = ledger.trials()
    assert trial["abort_reason"] == "workspace" and fake.stopped == 1
    fn.close()


def test_state_policy_without_calibration_is_refused(ledger):
    fake = FakeAuboRpcClient()
    fn = make_real_trial_fn(HOST, client_factory=lambda: fake, input_fn=scripted([]),
                            calibration=None, policy_loader=lambda s: StubPolicy(),
                            out=io.StringIO())  # fmt: skip
    fn.calibration.source_pos = None
    with pytest.raises(MpregError, match="calibration JSON"):
        fn.preflight(_specs(ledger, 1))
    fn.close()


# ---------------------------------------------------------------------- manual operator flow
def test_manual_flow_logs_what_the_operator_entered_and_stays_blind(ledger):
    specs = _specs(ledger, 3)
    answers = [
        "",
        "",
        "s",
        "clean insertion",  # reset, end, success, note
        "",
        "",
        "x",
        "a",
        "2",
        "unplug",
        "",  # typo re-asked, abort joint_limit, phase unplug
        "",
        "",
        "f",
        "",
        "e-stop pressed",  # failure, phase default (start), note
    ]
    input_fn = scripted(answers)
    out = io.StringIO()
    fn = make_real_trial_fn(
        HOST,
        manual=True,
        blinded=True,
        input_fn=input_fn,
        operator="op-b",
        out=out,
        client_factory=lambda: pytest.fail("manual mode must not connect"),
    )
    summary = run_plan(ledger, Plan(specs, blinded=True), SerialExecutor(), fn, runner="real")
    assert summary.logged == 3 and list(input_fn.remaining) == []
    t = ledger.trials()
    assert [r["success"] for r in t] == [True, False, False]
    assert [r["aborted"] for r in t] == [False, True, False]
    assert [r["abort_reason"] for r in t] == [None, "joint_limit", None]
    assert [r["phase_reached"] for r in t] == ["done", "unplug", "start"]
    assert [r["note"] for r in t] == ["clean insertion", None, "e-stop pressed"]
    assert {r["runner"] for r in t} == {"real"} and {r["operator"] for r in t} == {"op-b"}
    assert [r["condition"] for r in t] == ["seen", "pose", "lighting"]
    for r in t:
        assert r["duration_s"] is not None and r["duration_s"] >= 0
        assert all(r[m] is None for m in METRICS if m != "duration_s")
    assert set(summary.trials) == {"K7", "K8", "K9"}
    shown = out.getvalue()
    for code in ("K7", "K8", "K9"):
        assert f"code {code}" in shown
    for name, label in SETTINGS.items():
        assert not re.search(rf"\b{re.escape(name)}\b", shown, re.IGNORECASE), name
        assert label.lower() not in shown.lower(), label
    assert "full.pt" not in shown and "b" * 12 not in shown
    assert "dx=" in shown and "key light: tilt" in shown  # pose and lighting setup shown
    assert ledger.verify().ok


def test_free_text_abort_reason_and_unblinded_display(ledger):
    specs = _specs(ledger, 1, blinded_codes=False)
    out = io.StringIO()
    fn = make_real_trial_fn(
        HOST,
        manual=True,
        blinded=False,
        out=out,
        operator="op-c",
        input_fn=scripted(["", "", "a", "cable snagged", "", ""]),
    )
    run_plan(ledger, Plan(specs), SerialExecutor(), fn, runner="real")
    (trial,) = ledger.trials()
    assert trial["abort_reason"] == "cable snagged" and trial["aborted"]
    assert "setting full" in out.getvalue()


def test_sdk_error_mid_trial_stops_the_arm_and_the_operator_decides(ledger, calibration):
    calls = {"n": 0}

    def wrench(_c):
        calls["n"] += 1
        if calls["n"] > 12:
            raise RuntimeError("rpc timeout (fake)")
        return [0.0] * 6

    fake = FakeAuboRpcClient(wrench=wrench)
    out = io.StringIO()
    fn = _real_fn(fake, calibration, ["", "a", "lost connection", "", ""], StubPolicy(), out)
    run_plan(ledger, Plan(_specs(ledger, 1)), SerialExecutor(), fn, runner="real")
    (trial,) = ledger.trials()
    assert trial["aborted"] and trial["abort_reason"] == "lost connection"
    assert fake.stopped == 1 and "rpc timeout" in out.getvalue()
    assert json.loads(trial["run_params"])["realised"]["real"]["error"].startswith("RuntimeError")
    fn.close()


def test_real_criteria_defaults_are_the_simulators():
    """The real runner keeps its own copy of the criteria's defaults (it must not import
    MuJoCo); this pins the copy to `EnvConfig`'s, so a changed default cannot drift apart."""
    from dataclasses import fields

    from mpreg.runner import real_rollout as rr
    from mpreg.sim.env import EnvConfig

    sim = {f.name: f.default for f in fields(EnvConfig)}
    assert rr.DEFAULT_CRITERIA == {k: sim[k] for k in rr.DEFAULT_CRITERIA}
    assert (rr.MAX_TARGET_LEAD_M, rr.MAX_TARGET_LEAD_RAD) == (
        sim["max_target_lead_m"], sim["max_target_lead_rad"])  # fmt: skip
