"""A policy defined outside mpreg (examples/torch_policy_adapter.py) runs the locked smoke
protocol's schedule through `mpreg run --policy`, and its trials sit in the ledger exactly like
mpreg's: same record, runner, run_params, slot, blinding; only the checkpoint row differs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.ledger.errors import MpregError
from mpreg.ledger.store import Ledger
from mpreg.ledger.vocabulary import METRICS
from mpreg.runner.policy_api import ChunkedPolicy, checkpoint_policy

runner = CliRunner()
EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "torch_policy_adapter.py"
FACTORY = f"{EXAMPLE}:make_policy"
FOREIGN_SETTING = "neither"
# Columns whose values come from the policy's behaviour, the clock or the chain.
BEHAVIOUR = {"success", "aborted", "abort_reason", "phase_reached", *METRICS}
VOLATILE = {"id", "hash", "prev_hash", "started_at", "ended_at", "recorded_at", "checkpoint_id"}


@pytest.fixture(scope="module")
def foreign_checkpoint(trained_study, tmp_path_factory):
    """The example policy behaviour-cloned on the study's demonstrations (plain state_dict)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("example_adapter", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path_factory.mktemp("foreign") / "mlp.pt"
    mod.train_bc(trained_study["demos"], out, iterations=60)
    return out


def _demos_sha(trained_study) -> str:
    return json.loads((Path(trained_study["demos"]) / "meta.json").read_text())["dataset_sha256"]


def _run(*args: str):
    res = runner.invoke(app, ["run", "--executor", "serial", "-q", "-f", "json", *args])
    return res


def _copy(url: str, tmp_path: Path, name: str) -> str:
    db = tmp_path / name
    shutil.copy(url.removeprefix("sqlite:///"), db)
    return f"sqlite:///{db}"


def _rows(url: str) -> list[dict]:
    import sqlalchemy as sa

    eng = sa.create_engine(url)
    with eng.connect() as c:
        rows = [dict(r._mapping) for r in c.execute(sa.text("SELECT * FROM trials ORDER BY id"))]
    eng.dispose()
    return rows


@pytest.mark.slow
def test_foreign_policy_trials_are_logged_like_mpregs(
    study_ledger, trained_study, foreign_checkpoint, tmp_path
):
    control = _copy(study_ledger, tmp_path, "control.db")  # the same study, mpreg only
    res = _run("--policy", FACTORY, "--checkpoint", str(foreign_checkpoint),
               "--setting", FOREIGN_SETTING, "--demos-sha256", _demos_sha(trained_study),
               "--ledger", study_ledger)  # fmt: skip
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["logged"] == 20  # the whole schedule, in its order
    assert _run("--ledger", control).exit_code == 0

    with Ledger.open(study_ledger) as lg:
        assert lg.verify().ok
        cks = {c["id"]: c for c in lg.checkpoints()}
        slots = {s["id"]: s for s in lg.slots(lg.latest_protocol()["id"])}
    foreign = [c for c in cks.values() if checkpoint_policy(c)]
    assert len(foreign) == 1
    fk = foreign[0]
    from mpreg.policy.checkpoint import checkpoint_sha256

    assert fk["sha256"] == checkpoint_sha256(foreign_checkpoint)  # the file's own sha256
    own = next(c for c in cks.values() if c["setting"] == FOREIGN_SETTING and c is not fk)
    # registered like any checkpoint: same setting, training seed, weights, demos
    for k in ("setting", "training_seed", "weights", "demos_sha256", "external"):
        assert fk[k] == own[k], k
    assert fk["config"]["factory"] == FACTORY and fk["config"]["policy"]["obs_mode"] == "state"

    got, ref = _rows(study_ledger), _rows(control)
    assert len(got) == len(ref) == len(slots) == 20
    assert set(got[0]) == set(ref[0])
    by_slot = {r["slot_id"]: r for r in ref}
    n_foreign = 0
    for row in got:
        twin = by_slot[row["slot_id"]]
        is_foreign = row["checkpoint_id"] == fk["id"]
        n_foreign += is_foreign
        assert (row["setting"] == FOREIGN_SETTING) == is_foreign
        for col in set(row) - BEHAVIOUR - VOLATILE:
            # run_params holds the episode's drawn condition values: same slot, same draw
            assert row[col] == twin[col], (col, row[col], twin[col])
        assert row["checkpoint_id"] == twin["checkpoint_id"] or is_foreign
    assert n_foreign == 4

    # replicate check and report treat the foreign trials like any other
    checks = {}
    for name, url in (("foreign", study_ledger), ("control", control)):
        res = runner.invoke(app, ["replicate", "check", "--format", "json", "--ledger", url])
        assert res.exit_code in (0, 1), res.output
        checks[name] = sorted(
            (d["kind"], d["severity"]) for d in json.loads(res.stdout)["deviations"]
        )
    assert checks["foreign"] == checks["control"]
    rep = runner.invoke(app, ["report", "--format", "json", "--ledger", study_ledger])
    assert rep.exit_code == 0, rep.output
    doc = json.loads(rep.stdout)
    per = {s["setting"]: s for s in doc["settings"]}
    assert per[FOREIGN_SETTING]["trials"] == 4
    assert sum(s["trials"] for s in per.values()) == 20


def test_mpreg_run_leaves_foreign_cells_out_and_bad_policies_write_nothing(
    study_ledger, trained_study, foreign_checkpoint, tmp_path
):
    with Ledger.open(study_ledger) as lg:
        n_ck = len(lg.checkpoints())
    bad = tmp_path / "bad_policy.py"
    bad.write_text("def make_policy(path):\n    raise RuntimeError('weights do not fit')\n")
    for args, msg in (
        (["--policy", "no_such_module_xyz:make"], "cannot import policy"),
        (["--policy", "not a ref"], "--policy must be"),
        (["--policy", f"{bad}:make_policy", "--checkpoint", str(foreign_checkpoint),
          "--setting", FOREIGN_SETTING], "weights do not fit"),
        (["--policy", FACTORY, "--checkpoint", str(foreign_checkpoint), "--setting", "nope"],
         "not in the locked protocol"),
        (["--policy", FACTORY, "--condition", "seen"], "no --condition"),
    ):  # fmt: skip
        res = _run(*args, "--ledger", study_ledger)
        assert res.exit_code == 2, (args, res.output)
        assert msg in res.stderr and "Traceback" not in res.output
    with Ledger.open(study_ledger) as lg:
        assert len(lg.checkpoints()) == n_ck and lg.trials() == []
    # a checkpoint whose pickle would run code is refused by the adapter's weights_only load
    evil = tmp_path / "evil.pt"
    evil.write_bytes(b"\x80\x04cposix\nsystem\n(S'echo owned'\ntR.")
    res = _run("--policy", FACTORY, "--checkpoint", str(evil), "--setting", FOREIGN_SETTING,
               "--ledger", study_ledger)  # fmt: skip
    assert res.exit_code == 2 and "could not load" in res.stderr
    with Ledger.open(study_ledger) as lg:
        assert len(lg.checkpoints()) == n_ck
    # registered for one cell: plain `mpreg run` leaves its slots for `--policy`
    ok = _run("--policy", FACTORY, "--checkpoint", str(foreign_checkpoint), "--setting",
              FOREIGN_SETTING, "--limit", "0", "--ledger", study_ledger)  # fmt: skip
    assert ok.exit_code == 0, ok.output
    own = _run("--limit", "2", "--ledger", study_ledger)
    assert own.exit_code == 0, own.output
    assert "left out 4 pending slot(s) whose checkpoint runs under a foreign policy" in own.stderr
    with Ledger.open(study_ledger) as lg:
        assert [t["setting"] for t in lg.trials()] and all(
            t["setting"] != FOREIGN_SETTING for t in lg.trials()
        )


class _Chunker:
    def reset(self, seed: int) -> None:
        self.calls = 0

    def act(self, obs):
        self.calls += 1
        return np.arange(33, dtype=np.float32).reshape(3, 11) + 100 * self.calls


def test_chunks_are_executed_in_order_and_shapes_checked():
    p = ChunkedPolicy(_Chunker(), "t:f")
    p.reset(5)
    got = [p.act({}) for _ in range(4)]
    assert [g[0] for g in got] == [100.0, 111.0, 122.0, 200.0]  # a chunk, then a new call
    p.reset(5)
    assert p.act({})[0] == 100.0  # reset clears the queue

    class Wrong(_Chunker):
        def act(self, obs):
            return np.zeros((2, 7))

    w = ChunkedPolicy(Wrong(), "t:g")
    w.reset(0)
    with pytest.raises(MpregError, match=r"shape \(2, 7\)"):
        w.act({})
    with pytest.raises(MpregError, match="has no reset"):
        ChunkedPolicy(object(), "t:h")
