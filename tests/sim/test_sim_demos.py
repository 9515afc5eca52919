import json

import numpy as np
import pytest
from typer.testing import CliRunner

from mpreg.ledger.errors import MpregError
from mpreg.sim.demos import dataset_hash, load_demos, record_demos


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "ds"
    return record_demos(out, n=2, seed=0)


def test_record_load_roundtrip(dataset):
    ds = load_demos(dataset.path)
    assert ds.sha256 == dataset.sha256 == dataset_hash(dataset.path)
    assert len(ds.episodes) == 2
    meta = json.loads((dataset.path / "meta.json").read_text())
    assert meta["dataset_sha256"] == ds.sha256
    assert meta["obs_mode"] == "state" and meta["policy_hz"] == 10
    assert len(meta["episode_seeds"]) == 2 and all(meta["episode_success"])
    for ep, src in zip(ds.episodes, dataset.episodes, strict=True):
        assert ep["state"].dtype == np.float32 and ep["action"].shape[1] == 11
        assert ep["state"].shape == (ep["action"].shape[0], len(meta["state_names"]))
        assert np.array_equal(ep["state"], src["state"])


def test_same_seed_same_hash(dataset, tmp_path):
    again = record_demos(tmp_path / "again", n=1, seed=0)
    first = (dataset.path / "episode_000.npz").read_bytes()
    assert (again.path / "episode_000.npz").read_bytes() == first


def test_hash_mismatch_raises(dataset, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(dataset.path, copy)
    f = copy / "episode_001.npz"
    data = bytearray(f.read_bytes())
    data[-30] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(MpregError, match="hash mismatch"):
        load_demos(copy)
    with pytest.raises(MpregError):
        record_demos(copy, n=1)  # not empty


def test_cli_record_and_info(tmp_path, dataset):
    from mpreg.cli.main import app

    runner = CliRunner()
    out = tmp_path / "cli_ds"
    res = runner.invoke(
        app, ["demos", "record", "--n", "1", "--out", str(out), "--seed", "3", "--no-progress"]
    )
    assert res.exit_code == 0, res.output
    sha = res.stdout.strip().splitlines()[-1]
    assert sha == dataset_hash(out)
    res = runner.invoke(app, ["demos", "info", str(dataset.path), "--format", "json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["dataset_sha256"] == dataset.sha256
    res = runner.invoke(app, ["demos", "info", str(dataset.path)])  # the default: a table
    assert res.exit_code == 0, res.output
    assert dataset.sha256 in res.stdout and not res.stdout.lstrip().startswith("{")
    res = runner.invoke(app, ["demos", "info", str(tmp_path / "missing")])
    assert res.exit_code == 2
    assert "mpreg: error" in res.stderr
