"""Pages mpreg writes and serves, opened in a real headless browser: Debian's chromium driven by
Playwright for Python (``executable_path``; never ``playwright install``). For report.html (as
a file and as served) and the Datasette pages of `mpreg serve`: no request leaves 127.0.0.1,
no console error, every figure drawn; a screenshot of each is kept (``$MPREG_TEST_ARTEFACTS``,
else pytest's temp dir) and its path printed."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from urllib.parse import urlparse

import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app

CHROMIUM = "/usr/bin/chromium"
# one chromium at a time under pytest-xdist (`make test`): the browser tests share one worker;
# `make test-fast` leaves them out (slow: a browser start per module)
pytestmark = [pytest.mark.xdist_group("chromium"), pytest.mark.slow]
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]  # fmt: skip
LOCAL_SCHEMES = {"file", "data", "about", "blob"}

# What every image and top-level SVG on a page measures (in CSS pixels), and what it draws.
FIGURES_JS = """() => {
  const out = [];
  for (const img of document.querySelectorAll('img')) {
    const r = img.getBoundingClientRect();
    out.push({kind: 'img', src: img.currentSrc || img.src, complete: img.complete,
              natural: img.naturalWidth * img.naturalHeight, w: r.width, h: r.height,
              marks: 1});
  }
  for (const svg of document.querySelectorAll('svg')) {
    if (svg.parentElement && svg.parentElement.closest('svg')) continue;
    const r = svg.getBoundingClientRect();
    out.push({kind: 'svg', src: svg.id || '(inline svg)', complete: true, natural: 1,
              w: r.width, h: r.height,
              marks: svg.querySelectorAll('path, rect, line, polyline, circle, text, use').length});
  }
  return out;
}"""


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    """Debian chromium under Playwright, a fresh user-data-dir; every request recorded, and
    any to another host than 127.0.0.1 aborted (and so reported, not sent)."""
    if not Path(CHROMIUM).is_file():
        pytest.fail(f"{CHROMIUM} missing: apt-get install -y -qq chromium (.ci/run does)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("playwright missing: pip install playwright (no `playwright install`)")
    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(
            str(profile), executable_path=CHROMIUM, headless=True, args=ARGS,
            viewport={"width": 1280, "height": 900},
        )  # fmt: skip
        ctx.requests = []  # type: ignore[attr-defined]
        ctx.outside = []  # type: ignore[attr-defined]

        def route(r):
            url = r.request.url
            ctx.requests.append(url)
            u = urlparse(url)
            if u.scheme in LOCAL_SCHEMES or u.hostname == "127.0.0.1":
                r.continue_()
            else:
                ctx.outside.append(url)
                r.abort()

        ctx.route("**/*", route)
        yield ctx
        ctx.close()


@pytest.fixture(scope="module")
def artefacts(tmp_path_factory) -> Path:
    """Where the screenshots go."""
    root = os.environ.get("MPREG_TEST_ARTEFACTS")
    out = Path(root) / "browser" if root else tmp_path_factory.mktemp("browser-screenshots")
    out.mkdir(parents=True, exist_ok=True)
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """`mpreg serve` in a subprocess on a free loopback port, ready when its root answers."""

    def __init__(self, ledger: str, *extra: str) -> None:
        self.port = _free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        cmd = [sys.executable, "-m", "mpreg.cli", "serve", "--port", str(self.port), *extra,
               "--ledger", ledger]  # fmt: skip
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"mpreg serve exited: {self.proc.stderr.read()}")
            try:
                with urllib.request.urlopen(self.base + "/", timeout=2) as r:
                    if r.status == 200:
                        return
            except OSError:
                time.sleep(0.3)
        self.stop()
        raise AssertionError("mpreg serve did not answer within 120 s")

    def stop(self) -> None:
        """End the server (SIGTERM, then SIGKILL) and collect it."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def _visit(ctx, url: str, shot: Path) -> list[dict]:
    """Open ``url``: no console error, no page error, no request off the machine, every
    figure drawn at a non-zero size; a full-page screenshot at ``shot``. Returns the figures."""
    page = ctx.new_page()
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    n_before = len(ctx.outside)
    resp = page.goto(url, wait_until="load")
    assert resp is None or resp.ok, (url, resp.status if resp else None)
    page.wait_for_load_state("networkidle")
    figures = page.evaluate(FIGURES_JS)
    page.screenshot(path=str(shot), full_page=True)
    page.close()
    assert errors == [], (url, errors)
    assert ctx.outside[n_before:] == [], (url, ctx.outside[n_before:])
    for f in figures:
        assert f["complete"] and f["natural"] > 0 and f["w"] > 0 and f["h"] > 0, (url, f)
        assert f["marks"] > 0, (url, f)
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 1000
    print(f"screenshot: {shot}")
    return figures


@pytest.fixture(scope="module")
def study(tmp_path_factory, study_factory):
    """A finished small study ledger and its report, written by `mpreg report --out`."""
    make_study = study_factory
    root = tmp_path_factory.mktemp("browse-study")
    url = make_study(root / "study.db")
    res = CliRunner().invoke(app, ["report", "--ledger", url, "--out", str(root / "report")])
    assert res.exit_code == 0, res.output
    return {"url": url, "report": root / "report"}


def test_report_html_in_chromium(browser, study, artefacts):
    report = study["report"]
    n_svg = len(list(report.glob("*.svg")))
    assert n_svg >= 3  # the report wrote its figures
    figures = _visit(browser, (report / "report.html").as_uri(), artefacts / "report_file.png")
    assert len([f for f in figures if f["kind"] == "svg"]) == n_svg  # every figure drawn


def test_served_ledger_and_report_in_chromium(browser, study, artefacts):
    server = Server(study["url"], "--report", str(study["report"]))
    try:
        base = server.base
        _visit(browser, base + "/", artefacts / "datasette_index.png")
        _visit(browser, base + "/study", artefacts / "datasette_database.png")
        _visit(browser, base + "/study/trials", artefacts / "datasette_trials.png")
        _visit(browser, base + "/study/per_setting_rates", artefacts / "datasette_rates.png")
        figs = _visit(browser, base + "/report/report.html", artefacts / "report_served.png")
        assert len([f for f in figs if f["kind"] == "svg"]) == len(
            list(study["report"].glob("*.svg"))
        )
        page = browser.new_page()
        page.goto(base + "/study/trials")
        headers = page.eval_on_selector_all("th", "els => els.map(e => e.textContent.trim())")
        page.close()
        assert "success" in headers and "setting" in headers
    finally:
        server.stop()
    assert all(urlparse(u).scheme in LOCAL_SCHEMES or urlparse(u).hostname == "127.0.0.1"
               for u in browser.requests)  # fmt: skip


def test_blinded_served_ledger_in_chromium(browser, tmp_path, artefacts, study_factory):
    url = study_factory(tmp_path / "running.db", logged=20)
    server = Server(url)
    try:
        _visit(browser, server.base + "/running/trials", artefacts / "datasette_blinded.png")
        page = browser.new_page()
        page.goto(server.base + "/running/trials")
        headers = page.eval_on_selector_all("th", "els => els.map(e => e.textContent.trim())")
        body = page.content()
        page.goto(server.base + "/report/report.html")
        missing = page.content()
        page.close()
    finally:
        server.stop()
    assert "condition" in headers and "success" not in headers and "setting" not in headers
    assert "Blinded" in body
    assert "Not found" in missing or "404" in missing


def test_the_checks_catch_an_outside_request_a_console_error_and_an_empty_figure(browser, tmp_path):
    """The harness itself: each of these pages must fail `_visit`."""
    pages = {
        "outside": '<img src="http://192.0.2.1/x.png" width="10" height="10">',
        "console": "<script>console.error('boom')</script><p>x</p>",
        "empty": '<svg width="0" height="0"><rect width="5" height="5"/></svg>',
        "broken": '<img src="missing.png" width="10" height="10">',
    }
    for name, body in pages.items():
        f = tmp_path / f"{name}.html"
        f.write_text(f"<!doctype html><html><body>{body}</body></html>")
        with pytest.raises(AssertionError):
            _visit(browser, f.as_uri(), tmp_path / f"{name}.png")
    assert any("192.0.2.1" in u for u in browser.outside)  # aborted, never sent
