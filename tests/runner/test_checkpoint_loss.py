"""`mpreg checkpoint loss`: a smoke training's loss history, as a table and as a figure."""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
from pathlib import Path

import numpy as np
import torch
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.ledger.store import Ledger

runner = CliRunner()


def _checkpoint(trained_study) -> dict:
    with Ledger.open(f"sqlite:///{trained_study['template']}") as lg:
        return lg.checkpoints()[0]


def test_loss_history_table_and_plot(trained_study, tmp_path):
    from PIL import Image

    from mpreg.policy.checkpoint import read_checkpoint

    ck = _checkpoint(trained_study)
    history = read_checkpoint(ck["path"])["meta"]["loss_history"]
    assert len(history) >= 2
    res = runner.invoke(app, ["checkpoint", "loss", ck["path"], "-f", "csv"])
    assert res.exit_code == 0, res.output
    rows = list(csv.DictReader(io.StringIO(res.stdout)))
    assert [int(r["iteration"]) for r in rows] == [h["iteration"] for h in history]
    assert np.allclose([float(r["loss"]) for r in rows], [h["loss"] for h in history])
    assert list(rows[0])[:3] == ["iteration", "loss", "diff"]
    # by ledger id, the file checked against the registered sha256; a figure with --out
    url = f"sqlite:///{trained_study['template']}"
    png = tmp_path / "loss.png"
    res = runner.invoke(app, ["checkpoint", "loss", str(ck["id"]), "--out", str(png),
                              "-f", "json", "--ledger", url])  # fmt: skip
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["sha256"] == ck["sha256"] and doc["setting"] == ck["setting"]
    with Image.open(png) as im:
        pixels = np.asarray(im.convert("L"), dtype=float)
    assert im.size == (960, 504) and pixels.std() > 10
    if os.environ.get("MPREG_TEST_ARTEFACTS"):
        shutil.copy(png, Path(os.environ["MPREG_TEST_ARTEFACTS"]) / "loss-curve.png")


def test_loss_refuses_code_and_changed_files(trained_study, tmp_path):
    ck = _checkpoint(trained_study)

    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    evil = tmp_path / "evil.pt"
    torch.save({"format": "mpreg-policy/1", "meta": {"x": Evil()}}, evil)
    res = runner.invoke(app, ["checkpoint", "loss", str(evil)])
    assert res.exit_code == 2 and "refused to load" in res.stderr
    assert "pwned" not in res.output
    empty = tmp_path / "empty.pt"
    torch.save({"format": "mpreg-policy/1", "meta": {"loss_history": []}}, empty)
    res = runner.invoke(app, ["checkpoint", "loss", str(empty)])
    assert res.exit_code == 2 and "no loss history" in res.stderr
    # a ledger checkpoint whose file changed since it was registered
    db = tmp_path / "ledger.db"
    shutil.copy(trained_study["template"], db)
    copy = tmp_path / "copy.pt"
    shutil.copy(ck["path"], copy)
    with open(copy, "ab") as fh:
        fh.write(b"\0")
    with Ledger.open(f"sqlite:///{db}") as lg:
        cid = lg.register_checkpoint("d" * 64, ck["setting"], path=str(copy))
    res = runner.invoke(app, ["checkpoint", "loss", str(cid), "--ledger", f"sqlite:///{db}"])
    assert res.exit_code == 2 and "the ledger expects dddddddddddd" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
