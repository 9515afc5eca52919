"""A ledger archive (`ledger export --archive`) of a small real study (the smoke protocol,
smoke-trained checkpoints, 20 sim trials) reproduces `report`, `replicate check` and
`replicate verdict` byte for byte, read-only, verifies against the heads quoted for the
ledger, and any edited byte of it fails `ledger verify --archive` in one line."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.ledger.archive import MAGIC

runner = CliRunner()


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}  # fmt: skip


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.slow
def test_archive_reproduces_the_study_and_refuses_any_edit(study_ledger, tmp_path):
    url = study_ledger
    res = runner.invoke(app, ["run", "--executor", "serial", "-q", "--ledger", url])
    assert res.exit_code == 0, res.output
    heads = tmp_path / "ledger_heads.txt"
    res = runner.invoke(app, ["ledger", "head", "--all", "--ledger", url])
    assert res.exit_code == 0
    heads.write_text(res.stdout)
    arc = tmp_path / "study.mpreg-archive"
    res = runner.invoke(app, ["ledger", "export", "--archive", str(arc), "--ledger", url])
    assert res.exit_code == 0, res.output
    assert res.stdout.strip() == heads.read_text().splitlines()[0]
    before = _sha(arc)

    def both(*args: str, out: str | None = None):
        """The command on the ledger and on the archive: (exit code, stdout) of each."""
        got = []
        for src, name in ((["--ledger", url], "ledger"), (["--archive", str(arc)], "archive")):
            extra = ["--out", str(tmp_path / out / name)] if out else []
            r = runner.invoke(app, [*args, *src, *extra])
            assert "Traceback" not in r.output
            got.append((r.exit_code, r.stdout))
        return got

    for cmd in (["replicate", "check", "--format", "json"],
                ["replicate", "verdict", "--format", "json", "--allow-deviations"],
                ["replicate", "verdict", "--format", "table", "--allow-deviations"],
                ["report", "--format", "json"], ["report", "--format", "markdown"]):  # fmt: skip
        on_ledger, on_archive = both(*cmd)
        assert on_ledger == on_archive, cmd
        assert on_ledger[1].strip()
    on_ledger, on_archive = both("report", "--format", "json", out="rep")
    assert on_ledger == on_archive and on_ledger[0] == 0
    written = _files(tmp_path / "rep" / "ledger")
    assert "report.json" in written and written == _files(tmp_path / "rep" / "archive")
    assert url.removeprefix("sqlite:///") in written["report.json"].decode()  # names its source

    res = runner.invoke(app, ["ledger", "verify", "--archive", str(arc), "--expect-file",
                              str(heads)])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert res.stdout == f"ok {heads.read_text().splitlines()[0]}\n"
    assert _sha(arc) == before  # every reader left the archive as it was

    wrong = tmp_path / "wrong_heads.txt"
    lines = heads.read_text().splitlines()
    wrong.write_text("\n".join([lines[0][:-1] + ("0" if lines[0][-1] != "0" else "1")]))
    res = runner.invoke(app, ["ledger", "verify", "--archive", str(arc), "--expect-file",
                              str(wrong)])  # fmt: skip
    assert res.exit_code == 1 and len(res.stderr.strip().splitlines()) == 1

    data = arc.read_bytes()
    header_end = data.index(b"\n", len(MAGIC))
    db_start = data.index(b"\n", header_end + 1) + 1
    spots = [0, len(MAGIC) + 3, header_end - 2, header_end + 10, db_start, db_start + 17,
             db_start + 4096 + 7, (db_start + len(data)) // 2, len(data) - 1]  # fmt: skip
    edited = tmp_path / "edited.mpreg-archive"
    for at in spots:
        for new in (data[:at] + bytes([data[at] ^ 0x01]) + data[at + 1 :], data[:at]):
            edited.write_bytes(new)
            res = runner.invoke(app, ["ledger", "verify", "--archive", str(edited)])
            lines = res.stderr.strip().splitlines()
            assert res.exit_code == 1, at
            assert len(lines) == 1 and lines[0].startswith("mpreg: ledger verify FAILED"), lines
            assert "Traceback" not in res.output
    edited.write_bytes(data + b"\0")
    assert runner.invoke(app, ["ledger", "verify", "--archive", str(edited)]).exit_code == 1
    res = runner.invoke(app, ["report", "--archive", str(edited)])
    assert res.exit_code != 0 and "edited or damaged" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_csv_import_says_it_starts_a_new_chain(tmp_path):
    from mpreg.data import data_path

    url = f"sqlite:///{tmp_path / 'l.db'}"
    assert runner.invoke(app, ["ledger", "init", "--ledger", url]).exit_code == 0
    res = runner.invoke(app, ["ledger", "import", str(data_path("sample", "sample_trials.csv")),
                              "--ledger", url])  # fmt: skip
    assert res.exit_code == 0
    assert "start a new hash chain" in res.stderr and "--archive" in res.stderr
    assert "do not apply" in res.stderr


@pytest.mark.postgres
def test_a_postgresql_ledger_archives_to_the_same_heads_and_report(tmp_path):
    """Every row of a PostgreSQL ledger is copied into the archive's SQLite database: same
    heads, same report; the archive names the ledger with its password masked."""
    import os

    from mpreg.data import data_path

    pg = os.environ.get("MPREG_TEST_POSTGRES_URL")
    if not pg:
        pytest.skip("no PostgreSQL server: set MPREG_TEST_POSTGRES_URL (.ci/run does)")
    from tests.conftest import _reset_postgres

    _reset_postgres(pg)
    scheme, rest = pg.split("://", 1)
    user, host = rest.split("@", 1)
    url = f"{scheme}://{user.split(':')[0]}:pw-not-shown-9@{host}"
    smoke, sample = data_path("protocols", "smoke.toml"), data_path("sample", "sample_trials.csv")
    for args in (["ledger", "init"], ["replicate", "init", str(smoke)],
                 ["ledger", "import", str(sample)]):  # fmt: skip
        res = runner.invoke(app, [*args, "--ledger", url])
        assert res.exit_code == 0, res.output
    heads = tmp_path / "heads.txt"
    heads.write_text(runner.invoke(app, ["ledger", "head", "--all", "--ledger", url]).stdout)
    arc = tmp_path / "pg.mpreg-archive"
    res = runner.invoke(app, ["ledger", "export", "--archive", str(arc), "--ledger", url])
    assert res.exit_code == 0, res.output
    assert b"pw-not-shown-9" not in arc.read_bytes()
    res = runner.invoke(app, ["ledger", "verify", "--archive", str(arc), "--expect-file",
                              str(heads)])  # fmt: skip
    assert res.exit_code == 0, res.output
    args = ["report", "--all-trials", "--format", "json"]
    on_pg = runner.invoke(app, [*args, "--ledger", url])
    on_arc = runner.invoke(app, [*args, "--archive", str(arc)])
    assert on_pg.exit_code == on_arc.exit_code == 0
    assert on_pg.stdout == on_arc.stdout and "pw-not-shown-9" not in on_arc.stdout
