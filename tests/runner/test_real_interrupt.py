"""Interrupting a real-robot trial (SIGTERM, a second Ctrl-C) stops the arm before unwinding.

Against the FAKE AUBO client (``runner/fake_aubo.py``; we have no controller): what is shown
is the order of the commands the runner sends and what the ledger keeps, not how a real arm
reacts. Signals are real (``os.kill`` of this process from inside the policy's step), so the
session's own handlers turn them into ``_Terminate`` / ``KeyboardInterrupt`` mid-rollout.
"""

from __future__ import annotations

import io
import json
import os
import signal

import pytest
from typer.testing import CliRunner

import mpreg.runner.real as real
from mpreg.cli.main import app
from mpreg.ledger.protocol import load_protocol, lock
from mpreg.ledger.schedule import store_schedule
from mpreg.ledger.store import Ledger
from mpreg.runner.executors import SerialExecutor
from mpreg.runner.fake_aubo import FakeAuboRpcClient
from mpreg.runner.plan import plan_schedule
from mpreg.runner.session import run_plan
from mpreg.sim.spaces import make_action

from .conftest import fast_protocol_text, scripted

HOST = "192.168.0.50"


class SignallingPolicy:
    """TEST DOUBLE for a policy: a small constant step; on its ``at``-th step it sends this
    process the ``signals`` (the operator's Ctrl-C, or a SIGTERM from a supervisor)."""

    def __init__(self, at: int = 0, signals: tuple[int, ...] = ()) -> None:
        self.at, self.signals, self.steps = at, signals, 0
        self.action = make_action(dpos=(0.001, 0.0, 0.0))

    def reset(self, seed=None) -> None:
        """Nothing to reset: the step is constant; the step count runs on across trials."""

    def act(self, _obs):
        self.steps += 1
        if self.steps == self.at:
            for sig in self.signals:
                os.kill(os.getpid(), sig)
        return self.action.copy()


@pytest.fixture
def url(tmp_path):
    """A ledger with the smoke protocol (3 s budget) locked and scheduled, and a registered
    (fileless) checkpoint per setting: the policy is a stub, nothing is trained."""
    u = f"sqlite:///{tmp_path / 'ledger.db'}"
    protocol = load_protocol(fast_protocol_text())
    with Ledger.init(u) as lg:
        locked = lock(lg, protocol)
        for i, s in enumerate(protocol.settings):
            sha = f"{i + 1:x}" * 64
            path = f"/nowhere/{s.name}.pt"
            lg.register_checkpoint(sha, s.name, protocol.training_seed(0), weights=s.weights,
                                   path=path)  # fmt: skip
        store_schedule(lg, locked.id, locked.protocol)
    return u


@pytest.fixture
def calibration(tmp_path):
    path = tmp_path / "cell.json"
    path.write_text(json.dumps({
        "source_socket": {"pos": [0.50, -0.05, 0.02], "yaw": 0.0},
        "target_socket": {"pos": [0.50, 0.05, 0.02], "yaw": 0.0},
    }))  # fmt: skip
    return str(path)


def _fn(fake, calibration, policy, answers=("",)):
    return real.make_real_trial_fn(
        HOST, input_fn=scripted(list(answers)), client_factory=lambda: fake, operator="op",
        calibration=calibration, policy_loader=lambda _s: policy, out=io.StringIO(),
        sleep=lambda _s: None,
    )  # fmt: skip


def _stopped_before_close(fake: FakeAuboRpcClient) -> None:
    """The arm was commanded to stop after the last target and before the disconnection."""
    names = fake.names()
    last_target = max(i for i, n in enumerate(names) if n == "servoCartesian")
    after = names[last_target + 1 :]
    assert after[:2] == ["setServoMode", "stopLine"], after
    assert fake.calls[last_target + 1] == ("setServoMode", (False,))
    assert names.index("disconnect") > last_target + 2
    assert fake.stopped == 1 and not fake.servo_mode


def _nothing_logged_for(lg: Ledger, slot_id: int) -> None:
    assert lg.count() == 0 and lg.verify().ok
    pid = lg.latest_protocol()["id"]
    assert lg.slot_start_counts(pid) == {slot_id: 1}  # started, so the rule applies to it
    assert lg.slot_trial(slot_id) is None


@pytest.mark.parametrize("how", ["SIGTERM", "second Ctrl-C"])
def test_an_interrupt_mid_rollout_stops_the_arm_and_logs_nothing(url, calibration, how):
    signals = (signal.SIGTERM,) if how == "SIGTERM" else (signal.SIGINT, signal.SIGINT)
    fake = FakeAuboRpcClient()
    policy = SignallingPolicy(at=3, signals=signals)
    fn = _fn(fake, calibration, policy)
    with Ledger.open(url) as lg:
        plan = plan_schedule(lg, limit=2)
        if how == "SIGTERM":
            summary = run_plan(lg, plan, SerialExecutor(), fn, runner="real")
            assert summary.terminated and summary.logged == 0
        else:
            with pytest.raises(KeyboardInterrupt):
                run_plan(lg, plan, SerialExecutor(), fn, runner="real")
        fn.close()
        assert policy.steps == 3  # the rollout ended at the interrupt
        _stopped_before_close(fake)
        _nothing_logged_for(lg, plan.specs[0].slot_id)


def test_a_failed_stop_after_an_interrupt_is_one_line_on_stderr(url, calibration, capsys):
    fake = FakeAuboRpcClient()
    motion = fake.getRobotInterface("rob1").getMotionControl()

    def stop_line(_acc, _acc_rot):
        raise RuntimeError("rpc timeout\n(fake)")

    motion.stopLine = stop_line
    fn = _fn(fake, calibration, SignallingPolicy(at=2, signals=(signal.SIGTERM,)))
    with Ledger.open(url) as lg:
        plan = plan_schedule(lg, limit=1)
        summary = run_plan(lg, plan, SerialExecutor(), fn, runner="real")
        fn.close()
        assert summary.terminated
        _nothing_logged_for(lg, plan.specs[0].slot_id)
    err = capsys.readouterr().err
    (line,) = [ln for ln in err.splitlines() if "stopping the arm" in ln]
    assert "rpc timeout (fake)" in line and line.endswith("use the emergency stop")
    assert not fake.servo_mode  # the steps after the failed one were still attempted


def test_another_signal_during_the_stop_does_not_cut_it_short(url, calibration):
    """SIGTERM, then a second one while servo mode is being left: stopLine is still sent,
    and the second SIGTERM still reaches the session (it ends the run as the first did)."""
    fake = FakeAuboRpcClient()
    motion = fake.getRobotInterface("rob1").getMotionControl()
    set_servo, sent = motion.setServoMode, []

    def set_servo_mode(on):
        if not on and not sent:  # once: later calls may come after the session's handlers
            sent.append(True)
            os.kill(os.getpid(), signal.SIGTERM)
        return set_servo(on)

    motion.setServoMode = set_servo_mode
    fn = _fn(fake, calibration, SignallingPolicy(at=2, signals=(signal.SIGTERM,)))
    with Ledger.open(url) as lg:
        plan = plan_schedule(lg, limit=2)
        summary = run_plan(lg, plan, SerialExecutor(), fn, runner="real")
        fn.close()
        assert summary.terminated
        _stopped_before_close(fake)
        _nothing_logged_for(lg, plan.specs[0].slot_id)


@pytest.mark.parametrize(
    ("how", "code", "message"),
    [
        ("SIGTERM", 143, "stopped by SIGTERM; the trials in flight were abandoned"),
        ("SIGINT", 130, "stopped by Ctrl-C after logging the trials in flight"),
        ("SIGINT SIGINT", 130, "stopped by a second Ctrl-C after logging 0 trial(s)"),
    ],
)
def test_mpreg_run_real_exits_as_the_sim_runner(url, calibration, monkeypatch, how, code, message):
    """`mpreg run --runner real`: SIGTERM (or a second Ctrl-C) mid-rollout stops the arm, logs
    nothing and exits 143 (130); a first Ctrl-C lets the trial finish and be recorded, then
    exits 130 (as the sim runner does)."""
    fake = FakeAuboRpcClient()
    policy = SignallingPolicy(at=3, signals=tuple(getattr(signal, n) for n in how.split()))
    make = real.make_real_trial_fn

    def with_fake(host, **kwargs):
        assert host == HOST
        kwargs.update(client_factory=lambda: fake, policy_loader=lambda _s: policy,
                      input_fn=scripted(["", "f", "", ""]), sleep=lambda _s: None)  # fmt: skip
        return make(host, **kwargs)

    monkeypatch.setattr(real, "make_real_trial_fn", with_fake)
    cli = CliRunner()
    res = cli.invoke(app, ["run", "--runner", "real", "--robot-host", HOST, "--operator", "op",
                           "--calibration", calibration, "--ledger", url])  # fmt: skip
    assert res.exit_code == code, res.output
    assert message in res.stderr and "Traceback" not in res.output
    assert fake.names()[-2:] == ["logout", "disconnect"] and not fake.servo_mode
    verify = cli.invoke(app, ["ledger", "verify", "--ledger", url])
    assert verify.exit_code == 0, verify.output
    with Ledger.open(url) as lg:
        pid = lg.latest_protocol()["id"]
        first = lg.slots(pid)[0]["id"]
        assert lg.slot_start_counts(pid) == {first: 1}  # no slot after the signal started
        if how != "SIGINT":
            _stopped_before_close(fake)
            assert lg.count() == 0 and lg.slot_trial(first) is None
        else:  # the trial ran to its budget and the operator recorded it; no stop needed
            assert fake.stopped == 0
            (trial,) = lg.trials()
            assert trial["slot_id"] == first and trial["runner"] == "real"
            assert not trial["success"] and not trial["aborted"]
