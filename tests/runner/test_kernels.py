"""The reference kernels (numpy and torch capped at AVX2) are what the suite computes with,
and the shell form sets the same variables in a fresh process."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from mpreg.runner.kernels import REFERENCE_KERNELS, apply_reference_kernels, kernels_in_use, main


def test_the_suite_runs_on_the_reference_kernels():
    k = kernels_in_use()
    assert k["torch_cpu_capability"] == "AVX2"
    assert "X86_V4" not in k["numpy_simd"] and "X86_V3" in k["numpy_simd"]
    assert k["env"] == {key: os.environ[key] for key in REFERENCE_KERNELS}


def test_applying_after_import_is_refused_and_a_given_mapping_keeps_its_values(monkeypatch):
    apply_reference_kernels()  # all set already (conftest): nothing to do, nothing refused
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA")
    with pytest.raises(RuntimeError, match="before numpy and torch is imported"):
        apply_reference_kernels()
    assert "ONEDNN_MAX_CPU_ISA" not in os.environ  # nothing set after the fact
    env = {"ATEN_CPU_CAPABILITY": "default"}
    apply_reference_kernels(env)
    assert env["ATEN_CPU_CAPABILITY"] == "default"
    assert {k: v for k, v in env.items() if k != "ATEN_CPU_CAPABILITY"} == {
        k: v for k, v in REFERENCE_KERNELS.items() if k != "ATEN_CPU_CAPABILITY"
    }


def test_export_lines_set_them_in_a_fresh_shell():
    clean = {k: v for k, v in os.environ.items() if k not in REFERENCE_KERNELS}
    py = sys.executable
    script = f'eval "$({py} -m mpreg.runner.kernels --export)"; {py} -m mpreg.runner.kernels --show'
    r = subprocess.run(["bash", "-c", script], env=clean, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    shown = json.loads(r.stdout)
    assert shown["env"] == REFERENCE_KERNELS and shown["torch_cpu_capability"] == "AVX2"


def test_a_bad_argument_is_one_line_and_exit_2(capsys):
    assert main(["--bogus"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.strip().splitlines()) == 1 and err.startswith("usage:")
