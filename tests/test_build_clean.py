"""The project builds with no setuptools warning from its own configuration (SPDX license,
license file, every data folder declared), and the wheel carries the package data.

Builds a wheel from a copy of the sources in a temporary directory (`pip wheel --no-deps
--no-build-isolation`: the installed setuptools, no network) and fails on any warning line
the build prints, except pip's own notes that byte-compiling is disabled.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# lines pip/setuptools print for their own options, not for the project's configuration
HARMLESS = re.compile(r"byte-compiling is disabled")
WARNING = re.compile(r"warn|deprecat|absent from", re.IGNORECASE)


def _sources(tmp_path: Path) -> tuple[dict, Path]:
    """The project's configuration and a copy of what a build reads."""
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", *conf["project"]["license-files"]):
        shutil.copy(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for folder in sorted(set(conf["tool"]["setuptools"]["package-dir"].values())):
        shutil.copytree(ROOT / folder, src / folder, ignore=ignore)
    return conf, src


def _warnings(text: str) -> list[str]:
    return [
        ln.strip() for ln in text.splitlines() if WARNING.search(ln) and not HARMLESS.search(ln)
    ]


def test_wheel_builds_without_setuptools_warnings(tmp_path):
    conf, src = _sources(tmp_path)
    assert conf["project"]["license"] == "MIT"
    res = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-v",
         "-w", str(tmp_path / "dist"), str(src)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    assert _warnings(res.stdout + res.stderr) == []
    (wheel,) = (tmp_path / "dist").glob("mpreg-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        meta = zf.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "License-Expression: MIT" in meta
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    shipped = {str(p.relative_to(ROOT / "data")) for p in (ROOT / "data").rglob("*")
               if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".py"}  # fmt: skip
    assert shipped and {f"mpreg/data/{s}" for s in shipped} <= names


def test_editable_build_prints_no_warning_under_the_makefiles_filter(tmp_path):
    """`make demo`'s editable install: setuptools' build_editable, with only the notice the
    Makefile filters (PYTHONWARNINGS="ignore:Editable installation") hidden."""
    _, src = _sources(tmp_path)
    code = "from setuptools import build_meta as b; import sys; b.build_editable(sys.argv[1])"
    env = {**os.environ, "PYTHONWARNINGS": "ignore:Editable installation"}
    (tmp_path / "ed").mkdir()
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path / "ed")], cwd=src, env=env,
                         capture_output=True, text=True, timeout=600)  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    assert _warnings(res.stdout + res.stderr) == []
    assert list((tmp_path / "ed").glob("mpreg-*.whl"))
    makefile = (ROOT / "Makefile").read_text()
    assert 'PYTHONWARNINGS="ignore:Editable installation"' in makefile
