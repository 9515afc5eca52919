"""Loading a torch file never runs code from it: every load path refuses a crafted pickle.

Each crafted file's pickle calls ``open(marker, "w")`` when unpickled by a full unpickler,
so a marker file on disk is proof that code from the file ran.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mpreg.ledger.errors import MpregError
from mpreg.policy.checkpoint import checkpoint_sha256, load_policy, read_checkpoint
from mpreg.policy.config import preset
from mpreg.policy.train import LAST, train


class _Payload:
    """An object whose unpickling creates ``marker`` (what a hostile file would do)."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _craft(path: Path, marker: Path, **fields) -> Path:
    """A torch file shaped like the real one (the given fields) with a payload inside."""
    torch.save({**fields, "payload": _Payload(marker)}, path)
    return path


def _assert_refused(exc: pytest.ExceptionInfo, path: Path, marker: Path) -> None:
    msg = str(exc.value)
    assert "\n" not in msg and "refused to load" in msg and str(path) in msg
    assert "io.open" in msg  # names what the file asked to call
    assert not marker.exists(), "code from the file ran"


def test_resume_refuses_a_crafted_last_pt(demos, tmp_path):
    out, marker = tmp_path / "run", tmp_path / "ran"
    out.mkdir()
    _craft(out / LAST, marker, run_key={}, iteration=5)
    with pytest.raises(MpregError) as exc:
        train(preset("smoke", iterations=3), demos, out, "full", 0, progress=False)
    _assert_refused(exc, out / LAST, marker)
    assert not (out / "policy.pt").exists()


def test_resume_refuses_a_state_that_is_not_one(demos, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    torch.save({"run_key": {}, "iteration": 2}, out / LAST)
    with pytest.raises(MpregError, match="not an mpreg training state") as exc:
        train(preset("smoke", iterations=3), demos, out, "full", 0, progress=False)
    assert "\n" not in str(exc.value) and "model" in str(exc.value)


def test_the_resume_state_is_plain_data(demos, tmp_path):
    out = tmp_path / "run"
    train(preset("smoke", iterations=4), demos, out, "full", 0, progress=False, stop_after=2)
    st = torch.load(out / LAST, map_location="cpu", weights_only=True)
    assert st["iteration"] == 2 and isinstance(st["generator"], torch.Tensor)


@pytest.mark.parametrize("loader", [read_checkpoint, load_policy])
def test_checkpoint_loaders_refuse_a_crafted_policy(tmp_path, loader):
    path, marker = tmp_path / "policy.pt", tmp_path / "ran"
    _craft(path, marker, format="mpreg-policy/1", meta={"setting": "full"}, state_dict={})
    with pytest.raises(MpregError) as exc:
        loader(path)
    _assert_refused(exc, path, marker)


def test_trial_runner_refuses_a_crafted_policy_even_with_its_hash(tmp_path):
    from mpreg.runner.sim_trial import load_verified_policy

    path, marker = tmp_path / "policy.pt", tmp_path / "ran"
    _craft(path, marker, format="mpreg-policy/1", meta={"setting": "full"}, state_dict={})
    with pytest.raises(MpregError) as exc:
        load_verified_policy(str(path), checkpoint_sha256(path), "full")
    _assert_refused(exc, path, marker)


def test_unreadable_checkpoint_is_one_line(tmp_path):
    path = tmp_path / "policy.pt"
    path.write_bytes(b"not a torch file at all\n" * 3)
    with pytest.raises(MpregError, match="cannot read checkpoint") as exc:
        read_checkpoint(path)
    assert "\n" not in str(exc.value)


def test_cli_train_refuses_a_crafted_last_pt(tmp_path):
    from typer.testing import CliRunner

    from mpreg.cli.main import app
    from mpreg.sim import demos as demos_mod

    d, out, marker = tmp_path / "demos", tmp_path / "run", tmp_path / "ran"
    demos_mod.record_demos(d, 1, seed=0)
    out.mkdir()
    _craft(out / LAST, marker, run_key={}, iteration=1)
    args = ["train", "--setting", "full", "--seed", "0", "--preset", "smoke",
            "--demos", str(d), "--out", str(out), "-q"]  # fmt: skip
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and "refused to load training state" in lines[0], r.output
    assert "Traceback" not in r.output and not marker.exists()


def _craft_demos(tmp_path: Path, marker: Path) -> Path:
    """A recorded dataset whose episode file holds a pickled object array, with meta.json's
    hash updated to match (as a hostile copy of a dataset would)."""
    import json

    import numpy as np

    from mpreg.sim.demos import EPISODE_GLOB, dataset_hash, record_demos

    d = tmp_path / "demos"
    record_demos(d, 1, seed=0)
    ep = sorted(d.glob(EPISODE_GLOB))[0]
    with np.load(ep) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["state"] = np.array([_Payload(marker)], dtype=object)
    with ep.open("wb") as f:
        np.savez(f, **arrays)  # object arrays are pickled inside the .npy
    meta = json.loads((d / "meta.json").read_text())
    meta["dataset_sha256"] = dataset_hash(d)
    (d / "meta.json").write_text(json.dumps(meta))
    return d


def test_demonstrations_with_pickled_objects_are_refused(tmp_path):
    from typer.testing import CliRunner

    from mpreg.cli.main import app
    from mpreg.sim.demos import load_demos

    marker = tmp_path / "ran"
    d = _craft_demos(tmp_path, marker)
    with pytest.raises(MpregError, match="cannot read episode file") as exc:
        load_demos(d)
    assert "\n" not in str(exc.value) and "pickle" in str(exc.value).lower()
    args = ["train", "--setting", "full", "--seed", "0", "--preset", "smoke",
            "--demos", str(d), "--out", str(tmp_path / "run"), "-q"]  # fmt: skip
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "Traceback" not in r.output and not marker.exists()
