"""`replicate export`: a locked protocol as an OSF-ready Markdown document whose embedded
canonical text hashes to the locked sha256; `[identity] registration` is optional (shipped
protocols keep their text and hash), checked, exported first and quoted by the report."""

from __future__ import annotations

import hashlib
import json

import pytest
from replicate_synth import Study, protocol_text
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.data import data_path
from mpreg.ledger.errors import MpregError
from mpreg.ledger.protocol import canonical_text, load_protocol, protocol_sha256
from mpreg.ledger.protocol_export import canonical_block

OSF = "https://osf.io/abcde"
runner = CliRunner()


def _invoke(*args: str, code: int = 0):
    res = runner.invoke(app, list(args))
    assert res.exit_code == code, res.output
    return res


@pytest.mark.parametrize(
    "name", ["paper-replication.toml", "sim-replication-cpu.toml", "sim-replication-v3.toml",
             "smoke.toml"],
)  # fmt: skip
def test_shipped_protocols_have_no_registration_key(name):
    p = load_protocol(data_path("protocols", name))
    assert p.identity.registration is None
    assert "registration" not in canonical_text(p)  # (their hashes: test_golden_protocol.py)


@pytest.mark.parametrize(
    "value", [OSF, "10.17605/OSF.IO/ABCDE", "doi:10.17605/osf.io/abcde",
              "https://doi.org/10.17605/OSF.IO/ABCDE"],
)  # fmt: skip
def test_registration_is_in_the_canonical_text_and_hash(value):
    plain = load_protocol(protocol_text())
    reg = load_protocol(protocol_text(**{"identity.registration": value}))
    assert reg.identity.registration == value
    assert f'registration = "{value}"' in canonical_text(reg)
    assert protocol_sha256(reg) != protocol_sha256(plain)
    again = load_protocol(canonical_text(reg))  # the canonical text parses back the same
    assert canonical_text(again) == canonical_text(reg)


@pytest.mark.parametrize("value", ["osf.io/abcde", "http://osf.io/x", "see OSF", "", "10.1/x"])
def test_a_registration_that_is_no_url_or_doi_is_refused(value):
    with pytest.raises(MpregError, match="identity.registration"):
        load_protocol(protocol_text(**{"identity.registration": value}))


def test_export_embeds_the_locked_text_and_its_hash(tmp_path):
    st = Study(tmp_path, text=protocol_text(**{"identity.registration": OSF}), schedule=False)
    st.ledger.close()
    md = _invoke("replicate", "export", "--ledger", st.url).stdout
    lines = md.splitlines()
    assert lines[0] == f"# Preregistration: {st.protocol.title} (v{st.protocol.version})"
    assert lines[2] == f"**Registration:** {OSF}"
    assert f"| locked at (UTC) | {st.locked.locked_at} |" in md
    assert f"| sha256 of the canonical text | `{st.locked.sha256}` |" in md
    for heading in ("## 1. Study information", "## 2. Design plan", "## 3. Sampling plan",
                    "## 4. Variables", "## 5. Analysis plan", "## 6. Other"):  # fmt: skip
        assert heading in md
    assert f"- **{st.protocol.primary.name}** (primary): " in md
    block = canonical_block(md)
    assert block == st.locked.text
    assert hashlib.sha256(block.encode()).hexdigest() == st.locked.sha256
    # --out writes the same document, whole
    out = tmp_path / "prereg.md"
    res = _invoke("replicate", "export", "--out", str(out), "--ledger", st.url)
    assert out.read_text() == md and "sha256 " + st.locked.sha256[:12] in res.stderr
    assert list(tmp_path.glob(".*partial")) == []


def test_export_names_the_protocol_asked_for_and_an_amendment(tmp_path):
    st = Study(tmp_path, schedule=False)
    st.ledger.close()
    amended = tmp_path / "v2.toml"
    amended.write_text(protocol_text(**{"identity.registration": OSF}))
    _invoke("replicate", "init", str(amended), "--amends", "1", "--reason", "registered at OSF",
            "--ledger", st.url)  # fmt: skip
    first = _invoke("replicate", "export", "--protocol-id", "1", "--ledger", st.url).stdout
    assert "**Registration:** not stated in the protocol" in first
    assert hashlib.sha256(canonical_block(first).encode()).hexdigest() == st.locked.sha256
    latest = _invoke("replicate", "export", "--ledger", st.url).stdout
    assert "| amends | protocol 1: registered at OSF |" in latest
    assert f"**Registration:** {OSF}" in latest
    res = _invoke("replicate", "export", "--protocol-id", "7", "--ledger", st.url, code=2)
    assert res.stderr.count("\n") == 1 and "Traceback" not in res.output


def test_export_refuses_a_ledger_without_a_protocol(tmp_path):
    url = f"sqlite:///{tmp_path / 'l.db'}"
    _invoke("ledger", "init", "--ledger", url)
    res = _invoke("replicate", "export", "--ledger", url, code=2)
    assert "no protocol is locked" in res.stderr


def test_report_quotes_the_registration(tmp_path):
    st = Study(tmp_path, text=protocol_text(**{"identity.registration": OSF}))
    st.append(st.records())
    st.ledger.close()
    out = tmp_path / "report"
    doc = json.loads(_invoke("report", "--ledger", st.url, "--out", str(out), "-f", "json").stdout)
    assert doc["scope"]["protocol"]["registration"] == OSF
    assert f"Preregistered at {OSF}." in (out / "report.md").read_text()
    assert f"Preregistered at {OSF}." in (out / "report.html").read_text()


@pytest.mark.parametrize(
    ("changes", "says"),
    [
        ({}, "solo (not declared: `design.training_mode` absent means solo): each run is "
             "trained on its own"),
        ({"design.training_mode": "solo"}, 'solo (`design.training_mode = "solo"`)'),
        ({"design.training_mode": "ensemble", "design.ensemble_size": 3},
         'ensemble of up to 3 runs (`design.training_mode = "ensemble"`, '
         "`design.ensemble_size = 3`): runs that train the same loss terms are trained "
         "together as one batched computation"),
    ],
)  # fmt: skip
def test_export_states_the_training_mode(tmp_path, changes, says):
    """Which mode trains the runs is part of what the lock means: the registration says it,
    and it is the mode the locked canonical text declares."""
    st = Study(tmp_path, text=protocol_text(**changes), schedule=False)
    st.ledger.close()
    md = _invoke("replicate", "export", "--ledger", st.url).stdout
    (line,) = [ln for ln in md.splitlines() if ln.startswith("**Training mode:**")]
    assert line.startswith(f"**Training mode:** {says}")
    assert "deviation, recorded in each checkpoint" in line
    other = "solo" if "ensemble" in changes.get("design.training_mode", "") else "ensemble"
    assert f"**Training mode:** {other}" not in md
    locked = load_protocol(canonical_block(md)).design  # the text the lock hashed agrees
    assert (locked.training_mode, locked.ensemble_size) == (
        changes.get("design.training_mode"),
        changes.get("design.ensemble_size"),
    )
    assert md.index("## 3. Sampling plan") < md.index(line) < md.index("## 4. Variables")
