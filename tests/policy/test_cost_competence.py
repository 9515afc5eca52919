"""Checkpoints kept along a training, and the cost-competence / ensemble-vs-solo script at
the smoke size (the real curve needs hours of CPU: bench/cost_competence.py)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from mpreg.data import data_path
from mpreg.policy.checkpoint import read_checkpoint
from mpreg.policy.config import preset
from mpreg.policy.train import KEPT, train

ROOT = Path(__file__).resolve().parents[2]


def _script():
    spec = importlib.util.spec_from_file_location("cost_competence", ROOT / "bench" /
                                                  "cost_competence.py")  # fmt: skip
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_kept_checkpoints_do_not_change_the_training(demos, tmp_path):
    cfg = preset("smoke", iterations=10)
    plain = train(cfg, demos, tmp_path / "a", "neither", 2, progress=False)
    kept = train(cfg, demos, tmp_path / "b", "neither", 2, progress=False, keep_every=4)
    assert kept.sha256 == plain.sha256  # keeping checkpoints leaves the run as it was
    paths = sorted((tmp_path / "b" / KEPT).glob("*.pt"))
    assert [p.name for p in paths] == ["policy-it0000004.pt", "policy-it0000008.pt"]
    meta = read_checkpoint(paths[0])["meta"]
    assert (meta["iterations"], meta["kept_of"]) == (4, 10)
    assert all(h["iteration"] <= 4 for h in meta["loss_history"])
    assert not (tmp_path / "a" / KEPT).exists()


def test_newcombe_matches_the_published_examples():
    # Newcombe (1998), Stat Med 17:873, Table II, method 10: 56/70 - 48/80 and 9/10 - 3/10
    nc = _script().newcombe
    assert [round(x, 4) for x in nc(56, 70, 48, 80)] == [0.2, 0.0524, 0.3339]
    assert [round(x, 4) for x in nc(9, 10, 3, 10)] == [0.6, 0.1705, 0.809]


@pytest.mark.slow
def test_curve_and_ensemble_comparison_at_smoke_size(tmp_path, capsys):
    shipped = data_path("demos")
    demos = next(p.parent for p in sorted(Path(shipped).glob("*/manifest.json")))
    lines = _script().main([
        "--preset", "smoke", "--iterations", "4", "--keep-every", "2", "--seeds", "0", "1",
        "--n", "1", "--conditions", "seen", "--protocol",
        str(data_path("protocols", "smoke.toml")), "--demos", str(demos), "--out",
        str(tmp_path), "--compare-ensemble",
    ])  # fmt: skip
    printed = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert printed == lines
    runs = [(r["seed"], r["iterations"]) for r in lines if "seed" in r]
    assert runs == [(0, 4), (0, 2), (1, 4), (1, 2)]  # the final checkpoint first
    assert all(r["env_seed0"] == 1_000_000 and r["total"][1] == 1 for r in lines if "seed" in r)
    pooled = {r["iterations"]: r["pooled_over_seeds"] for r in lines if "pooled_over_seeds" in r}
    assert set(pooled) == {2, 4} and all(v[1] == 2 for v in pooled.values())
    (cmp,) = [r for r in lines if "compare" in r]
    assert cmp["ensemble"][1] == cmp["solo"][1] == 2
    lo, hi = cmp["newcombe95"]
    assert lo <= cmp["difference"] <= hi
    assert set(cmp["run_rates"]) == {"solo", "ensemble"}
    meta = read_checkpoint(tmp_path / "smoke" / "ensemble-seed1" / "policy.pt")["meta"]
    assert meta["training_mode"] == {"kind": "ensemble", "size": 2, "member": 1}


@pytest.mark.slow
def test_an_interrupted_curve_resumes_from_its_log_without_rolling_out_twice(tmp_path, capsys):
    mod = _script()
    shipped = data_path("demos")
    demos = next(p.parent for p in sorted(Path(shipped).glob("*/manifest.json")))
    log = tmp_path / "curve.jsonl"
    argv = [
        "--preset", "smoke", "--iterations", "4", "--keep-every", "2", "--seeds", "0",
        "--n", "1", "--conditions", "seen", "--protocol",
        str(data_path("protocols", "smoke.toml")), "--demos", str(demos), "--out",
        str(tmp_path), "--log", str(log),
    ]  # fmt: skip
    first = mod.main(argv)
    logged = log.read_text()
    assert [json.loads(x) for x in logged.splitlines()] == [r for r in first if "seed" in r]
    calls = []
    mod._evaluate = lambda path, a: calls.append(path)  # any rollout now would be recorded
    second = mod.main(argv)
    assert calls == [] and second == first and log.read_text() == logged
    capsys.readouterr()
    table = mod.summarize([log]).splitlines()
    k = sum(r["total"][0] for r in first if "seed" in r and r["iterations"] == 4)
    assert table[0] == "| iterations | seed 0 | pooled over seeds [Wilson 95 %] |"
    assert [x.split(" | ")[0] for x in table[2:]] == ["| 2", "| 4"]
    assert table[3].split(" | ")[1] == f"{k}/1 (seen {k}/1)"
