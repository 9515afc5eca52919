"""bench/competence.py as issue 23's measurement drives it (bench/competence_recovery.sh), at
the smoke size: a shipped dataset by name, one JSON line per (tag, seed) appended to a file, a
second call skips what is there (resumable), and the summary's pooled counts, per-seed rates
and spread are the lines' own (the real measurement needs hours of CPU)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _script():
    spec = importlib.util.spec_from_file_location("competence", ROOT / "bench" / "competence.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_competence_lines_resume_and_summarize(tmp_path, monkeypatch, capsys):
    mod = _script()
    jsonl = tmp_path / "m.jsonl"
    args = ["competence.py", "--tag", "t", "--preset", "smoke", "--override", "iterations=2",
            "--demos", "seen-recovery-n15-seed0", "--n", "1", "--conditions", "seen",
            "--seed0", "2200000", "--protocol", str(ROOT / "data/protocols/recovery-cpu.toml"),
            "--out", str(tmp_path / "runs"), "--jsonl", str(jsonl)]  # fmt: skip
    monkeypatch.setattr(sys, "argv", [*args, "--seeds", "0", "1"])
    mod.main()
    rows = [json.loads(x) for x in jsonl.read_text().splitlines()]
    assert [r["seed"] for r in rows] == [0, 1]
    assert rows[0]["demos_sha256"].startswith("5951f1f74f00")
    assert all(set(r["success"]) == {"seen"} and r["n"] == 1 for r in rows)
    # each line says what it ran on: the CPU and the kernels (the suite's reference kernels)
    assert rows[0]["machine"]["vendor"] and rows[0]["machine"]["kernels"]["env"]
    assert rows[0]["machine"]["kernels"]["torch_cpu_capability"] == "AVX2"
    capsys.readouterr()
    monkeypatch.setattr(sys, "argv", [*args, "--seeds", "1"])
    mod.main()  # already measured: nothing trained, nothing appended
    assert len(jsonl.read_text().splitlines()) == 2
    assert "already in" in capsys.readouterr().err
    (summary,) = mod.summarize(jsonl)
    ks = [sum(v[0] for v in r["success"].values()) for r in rows]
    assert summary["pooled"][:2] == [sum(ks), 2]
    assert [s["k"] for s in summary["per_seed"]] == ks
    assert summary["worst_seed_rate"] == min(ks)
    assert summary["spread"] == max(ks) - min(ks)
    assert summary["per_class"]["seen"][:2] == [sum(ks), 2]


def _line(tag: str, seed: int, success: dict) -> dict:
    return {"tag": tag, "seed": seed, "env_seed0": 1, "n": 4, "its_per_s": 1.0,
            "success": {c: [k, 4, 0.0, 1.0] for c, k in success.items()}}  # fmt: skip


def test_summary_over_chosen_classes_and_its_table(tmp_path):
    """`--classes` pools only the named classes (lighting repeats seen under state
    observations), its χ² is over those counts, and `--table` prints the same numbers."""
    mod = _script()
    jsonl = tmp_path / "m.jsonl"
    lines = [_line("a", 0, {"seen": 4, "pose": 1, "lighting": 4}),
             _line("a", 1, {"seen": 1, "pose": 0, "lighting": 1})]  # fmt: skip
    jsonl.write_text("".join(json.dumps(x) + "\n" for x in lines))
    (every,) = mod.summarize(jsonl)
    (two,) = mod.summarize(jsonl, ["seen", "pose"])
    assert every["pooled"][:2] == [11, 24] and two["pooled"][:2] == [6, 16]
    assert set(two["per_class"]) == {"seen", "pose"}
    assert [s["k"] for s in two["per_seed"]] == [5, 1] and two["worst_seed_rate"] == 0.125
    from scipy.stats import chi2_contingency

    chi2 = chi2_contingency([[5, 3], [1, 7]], correction=False)[0]
    assert two["between_seeds_chi2"][0] == round(float(chi2), 2)
    assert every["between_seeds_chi2"][0] != two["between_seeds_chi2"][0]
    table = mod.markdown_table([two]).splitlines()
    assert table[0].startswith("| configuration | seen | pose | pooled")
    assert "**6/16 = 37.5 %**" in table[2] and "62.5 %, 12.5 %" in table[2]
    with pytest.raises(SystemExit, match="a seed 0 has no geometry"):
        mod.summarize(jsonl, ["seen", "geometry"])
