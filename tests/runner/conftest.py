"""A tiny but real study for runner tests: sim demos, smoke-trained checkpoints, a schedule."""

from __future__ import annotations

from pathlib import Path

import pytest

from mpreg.data import data_path

# Trials in runner tests are short: the smoke protocol with a 3 s task budget.
FAST_BUDGET = 3.0


def scripted(answers):
    """An operator ``input_fn`` answering from a list; fails loudly if the flow asks for more."""
    it = iter(answers)

    def input_fn(_prompt: str = "") -> str:
        try:
            return next(it)
        except StopIteration:
            raise AssertionError("the operator flow asked for more input than scripted") from None

    input_fn.remaining = it  # type: ignore[attr-defined]
    return input_fn


def signal_in_second_rehearsal_trial(monkeypatch, *signals: int, must_stop: bool = False):
    """Patch `mpreg rehearse` so that the operator's second reset (its second trial under way)
    sends this process ``signals``, and the sim-runner comparison fails the test if it runs.
    ``must_stop``: the trial must not go on after the signals. Returns the slot ids reset."""
    import os

    import mpreg.runner.rehearsal as R
    import mpreg.runner.sim_trial as sim_trial

    make = R.make_rehearsal_fn
    resets: list[int] = []

    def signalling_fn(*args, **kwargs):
        fn = make(*args, **kwargs)
        reset = fn.on_reset

        def on_reset(spec, drawn):
            resets.append(spec.slot_id)
            if len(resets) == 2:
                for sig in signals:
                    os.kill(os.getpid(), sig)
                if must_stop:
                    raise AssertionError("the signals did not stop the trial")
            reset(spec, drawn)

        fn.on_reset = on_reset
        return fn

    def no_sim_runner(_spec):
        raise AssertionError("the sim-runner comparison ran after the stop")

    monkeypatch.setattr(R, "make_rehearsal_fn", signalling_fn)
    monkeypatch.setattr(sim_trial, "run_sim_trial", no_sim_runner)
    return resets


def fast_protocol_text(**replace: str) -> str:
    text = data_path("protocols", "smoke.toml").read_text()
    text = text.replace("task_budget_s = 25.0", f"task_budget_s = {FAST_BUDGET}")
    for old, new in replace.items():
        text = text.replace(old, new)
    return text


@pytest.fixture
def fast_protocol():
    """The smoke protocol's text with a short task budget, as a function."""
    return fast_protocol_text


@pytest.fixture(scope="session")
def trained_study(tmp_path_factory):
    """Demos + one smoke checkpoint per setting, registered in a template ledger."""
    from mpreg.ledger.protocol import load_protocol, lock
    from mpreg.ledger.store import Ledger
    from mpreg.runner.study import train_protocol
    from mpreg.sim.demos import record_demos

    root = tmp_path_factory.mktemp("study")
    demos = root / "demos"
    record_demos(demos, n=2, seed=0)
    url = f"sqlite:///{root / 'template.db'}"
    with Ledger.init(url) as lg:
        lock(lg, load_protocol(fast_protocol_text()))
    train_protocol(url, demos, root / "ckpt", iterations=10, progress=False,
                   deviation="tests: 10 iterations")  # fmt: skip
    return {"root": root, "demos": demos, "template": Path(root / "template.db")}


@pytest.fixture
def study_ledger(trained_study, tmp_path):
    """A fresh copy of the template ledger with the schedule stored."""
    import shutil

    from mpreg.ledger.protocol import locked_protocol
    from mpreg.ledger.schedule import store_schedule
    from mpreg.ledger.store import Ledger

    db = tmp_path / "ledger.db"
    shutil.copy(trained_study["template"], db)
    url = f"sqlite:///{db}"
    with Ledger.open(url) as lg:
        locked = locked_protocol(lg)
        store_schedule(lg, locked.id, locked.protocol)
    return url


def private_checkpoint(url: str, checkpoint_id: int, dest: Path) -> Path:
    """Register in the ledger at ``url`` a private copy of checkpoint ``checkpoint_id``'s file
    at ``dest`` (same setting, training seed, weights, demos and config; a marker appended so
    its sha256 is its own), so the plan picks the copy (the latest registered checkpoint of its
    cell) and a test may tamper with it: the session's files other tests read stay as they are.
    """
    import shutil

    from mpreg.ledger.store import Ledger
    from mpreg.policy.checkpoint import checkpoint_sha256

    with Ledger.open(url) as lg:
        ck = lg.checkpoint(checkpoint_id)
        shutil.copy(ck["path"], dest)
        with open(dest, "ab") as f:
            f.write(b"private copy")
        lg.register_checkpoint(
            checkpoint_sha256(dest), ck["setting"], training_seed=ck["training_seed"],
            demos_sha256=ck["demos_sha256"], weights=ck["weights"], config=ck["config"],
            iterations=ck["iterations"], path=str(dest),
            software_version=ck["software_version"],
        )  # fmt: skip
    return dest
