"""The README's "A replication, step by step" runs as written on a CPU, and shipped protocols
are named from an installed mpreg (`replicate init NAME`, `replicate protocols`)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.data import resolve_protocol, shipped_protocols

ROOT = Path(__file__).resolve().parents[2]
BEGIN, END = "<!-- walkthrough:begin -->", "<!-- walkthrough:end -->"
# the one line the README says to change for a rehearsal, and what it becomes
FULL, TINY = "PROTOCOL=walkthrough-cpu", "PROTOCOL=walkthrough-smoke"

runner = CliRunner()


def walkthrough_commands(readme: str) -> list[str]:
    """The command lines of the README's walkthrough: its ```sh blocks between the markers."""
    assert readme.count(BEGIN) == 1 and readme.count(END) == 1
    section = readme[readme.index(BEGIN) : readme.index(END)]
    blocks = re.findall(r"```sh\n(.*?)```", section, flags=re.S)
    assert blocks, "no ```sh block between the walkthrough markers"
    return [ln for b in blocks for ln in b.splitlines() if ln.strip() and not ln.startswith("#")]


@pytest.mark.slow
def test_readme_walkthrough_runs_as_written(tmp_path):
    lines = walkthrough_commands((ROOT / "README.md").read_text())
    protocol_lines = [i for i, ln in enumerate(lines) if ln.split("#")[0].strip() == FULL]
    assert len(protocol_lines) == 1, "the README must set PROTOCOL=walkthrough-cpu once"
    lines[protocol_lines[0]] = TINY  # the documented substitution, nothing else
    script = ["set -euo pipefail"]
    for i, ln in enumerate(lines):  # each command as written, then a marker that it exited 0
        script += [ln, f"echo '@@ok {i}' >&2"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("MPREG_")}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["OMP_NUM_THREADS"] = "1"
    res = subprocess.run(
        ["bash", "-c", "\n".join(script)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    done = {int(m) for m in re.findall(r"^@@ok (\d+)$", res.stderr, flags=re.M)}
    failed = next((ln for i, ln in enumerate(lines) if i not in done), None)
    assert res.returncode == 0 and failed is None, (
        f"README walkthrough stopped at: {failed}\n{res.stderr[-4000:]}"
    )

    # every output is in the one folder the walkthrough names
    assert sorted(p.name for p in tmp_path.iterdir()) == ["walkthrough"]
    study = tmp_path / "walkthrough"
    report = json.loads((study / "report" / "report.json").read_text())
    assert (study / "report" / "report.html").stat().st_size > 0
    assert sum(r["trials"] for r in report["settings"]) == 20  # every slot of the smoke design
    assert len(list((study / "runs").rglob("*.pt"))) >= 5  # a checkpoint per setting
    head = res.stdout.strip().splitlines()[-1]  # the last command: ledger head
    assert re.fullmatch(r"20:[0-9a-f]{64}", head), head


def test_shipped_protocol_by_name(tmp_path):
    by_path = runner.invoke(
        app,
        ["replicate", "init", str(ROOT / "data/protocols/smoke.toml"), "--ledger",
         str(tmp_path / "a.db"), "-f", "json"],
    )  # fmt: skip
    by_name = runner.invoke(
        app, ["replicate", "init", "smoke", "--ledger", str(tmp_path / "b.db"), "-f", "json"]
    )
    assert by_path.exit_code == 0 and by_name.exit_code == 0, by_name.output
    assert json.loads(by_name.stdout)["sha256"] == json.loads(by_path.stdout)["sha256"]


def test_unknown_protocol_name_is_one_line(tmp_path):
    res = runner.invoke(app, ["replicate", "init", "nosuch", "--ledger", str(tmp_path / "c.db")])
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "nosuch" in lines[0] and "walkthrough-cpu" in lines[0]
    assert "Traceback" not in res.output and not (tmp_path / "c.db").exists()
    res = runner.invoke(app, ["replicate", "power", "--protocol", "missing/p.toml"])
    assert res.exit_code == 2 and "protocol file not found: missing/p.toml" in res.stderr


def test_replicate_protocols_lists_every_shipped_file():
    from mpreg.ledger.protocol import load_protocol

    res = runner.invoke(app, ["replicate", "protocols", "-f", "json"])
    assert res.exit_code == 0, res.output
    rows = {r["name"]: r for r in json.loads(res.stdout)}
    files = {p.stem for p in (ROOT / "data" / "protocols").glob("*.toml")}
    assert set(rows) == files == set(shipped_protocols())
    assert rows["walkthrough-cpu"]["preset"] == "cpu" and rows["walkthrough-cpu"]["slots"] == 80
    assert rows["walkthrough-smoke"]["slots"] == 20
    pin = load_protocol(resolve_protocol("walkthrough-cpu")).design.demos_sha256
    assert rows["walkthrough-cpu"]["demos_sha256"] == pin and len(pin) == 64
    assert rows["paper-replication"]["preset"] == "paper"
    assert (
        resolve_protocol("walkthrough-cpu") == ROOT / "data" / "protocols" / "walkthrough-cpu.toml"
    )


def test_walkthrough_protocols_pin_shipped_demos_and_run_on_cpu():
    from mpreg.ledger.protocol import load_protocol
    from mpreg.policy.config import preset
    from mpreg.sim.demos import shipped_for_sha

    for name in ("walkthrough-cpu", "walkthrough-smoke"):
        p = load_protocol(resolve_protocol(name))
        assert shipped_for_sha(p.design.demos_sha256) is not None, name
        cfg = preset(p.design.policy_preset)
        assert cfg.device == "cpu" and cfg.policy.obs_mode == p.design.observation == "state"
