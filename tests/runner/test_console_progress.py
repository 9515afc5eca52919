"""Progress on stderr in a log (not a terminal): plain lines every N percent or N seconds,
never a live bar's control codes; stdout keeps only data; stdout is line-buffered."""

from __future__ import annotations

import io
import subprocess
import sys

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.runner.console_progress import progress_bar


def _bar(file: io.StringIO, **kw):
    console = Console(file=file, force_terminal=False, width=80)
    return progress_bar(
        TextColumn("train x"), BarColumn(), MofNCompleteColumn(),
        TextColumn("{task.fields[loss]}"), console=console, **kw,
    )  # fmt: skip


def test_a_line_every_ten_percent_and_at_the_end():
    buf = io.StringIO()
    bar = _bar(buf, every_s=1e9, every_pct=10)
    bar.start()
    task = bar.add_task("t", total=200, loss="")
    for i in range(200):
        bar.update(task, completed=i + 1, loss=f"loss {1 / (i + 1):.3f}")
    bar.stop()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 11, lines  # 0 %, 10 %, ..., 100 %
    assert lines[0] == "train x   0% 0/200"
    assert lines[1] == "train x  10% 20/200 loss 0.050"
    assert lines[-1] == "train x 100% 200/200 loss 0.005"
    assert "\x1b" not in buf.getvalue() and "\r" not in buf.getvalue()


def test_a_line_per_interval_and_where_it_stopped():
    buf = io.StringIO()
    bar = _bar(buf, every_s=1e-9, every_pct=100)  # every update is past the interval
    bar.start()
    task = bar.add_task("t", total=10, loss="")
    for _ in range(3):
        bar.advance(task)
    bar.stop()
    lines = buf.getvalue().splitlines()
    assert lines == [
        "train x   0% 0/10", "train x  10% 1/10", "train x  20% 2/10", "train x  30% 3/10",
        "stopped at train x  30% 3/10",
    ]  # fmt: skip


def test_a_terminal_gets_rich_live_bar():
    console = Console(file=io.StringIO(), force_terminal=True)
    bar = progress_bar(console=console)
    assert type(bar) is Progress


def test_demos_progress_goes_to_stderr_not_stdout(tmp_path):
    res = CliRunner().invoke(app, ["demos", "record", "--out", str(tmp_path / "d"), "--n", "1"])
    assert res.exit_code == 0, res.output
    assert len(res.stdout.strip()) == 64 and "\n" not in res.stdout.strip()  # the sha256 only
    assert "recording demos" in res.stderr and "100%" in res.stderr
    last = [ln for ln in res.stderr.splitlines() if ln.startswith("recording demos")][-1]
    assert last.count("100%") == 1, last  # the bar's percentage once, not twice


def test_stdout_is_line_buffered_under_the_console_script(tmp_path):
    code = (
        "import sys\nfrom mpreg.cli.main import main\nsys.argv = ['mpreg', '--version']\n"
        "try:\n    main()\nexcept SystemExit:\n    pass\n"
        "sys.stderr.write(str(sys.stdout.line_buffering))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stderr == "True"
