"""The pinned-recipe demonstrations ship with mpreg (data/demos/) and travel between machines.

Recording the shipped recipe here must give the shipped bytes on the CPU family and library
versions the manifest names, and at least data within `DEMOS_ATOL` elsewhere (a failure there
is a finding: this machine's sim trajectories differ from the shipped ones; docs/sim.md).
`train --locked` trains on the shipped files when the protocol pins their sha256, and refuses
in one line a pin mpreg does not ship (study v3's 96469f6c...).
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from mpreg.data import data_path
from mpreg.ledger.errors import MpregError
from mpreg.ledger.version import library_versions
from mpreg.sim.demos import (
    BIT_IDENTICAL,
    DEMOS_ATOL,
    DIFFERENT,
    WITHIN_TOLERANCE,
    DemoDataset,
    compare_demos,
    dataset_hash,
    demos_for_protocol,
    load_demos,
    machine_family,
    shipped_demos,
    shipped_for_recipe,
    shipped_for_sha,
)

V3_PIN = "96469f6c0a66c35442c87a91a5abd6e6f3daf1643b98a790229e5ec7fa70bf87"


@pytest.fixture(scope="module")
def shipped():
    (s,) = [s for s in shipped_demos() if s.name == "seen-n15-seed0"]
    return s


@pytest.fixture(scope="module")
def recorded(shipped, tmp_path_factory):
    """The shipped recipe recorded here through the CLI: (stdout, stderr, dataset)."""
    from mpreg.cli.main import app

    out = tmp_path_factory.mktemp("rec") / "demos"
    r = shipped.recipe
    args = ["demos", "record", "--n", str(r["n"]), "--seed", str(r["seed"]),
            "--condition", r["condition"], "--obs-mode", r["obs_mode"], "--out", str(out),
            "--no-progress"]  # fmt: skip
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    return res.stdout, res.stderr, load_demos(out)


def test_shipped_dataset_is_what_its_manifest_says(shipped):
    ds = load_demos(shipped.path)
    man = json.loads((shipped.path / "manifest.json").read_text())
    assert dataset_hash(shipped.path) == ds.sha256 == man["dataset_sha256"] == shipped.sha256
    assert len(ds) == man["recipe"]["n"] == 15 and ds.meta["seed"] == man["recipe"]["seed"]
    assert ds.meta["software"]["mujoco"] == man["libraries"]["mujoco"]
    assert {"python", "numpy", "mujoco"} <= set(man["libraries"]) and man["cpu"]["vendor"]
    assert man["command"].startswith("mpreg demos record --n 15 --seed 0")
    assert shipped_for_sha(shipped.sha256) == shipped
    assert shipped_for_recipe(15, 0) == shipped and shipped_for_recipe(14, 0) is None
    assert shipped_for_recipe(15, 0, disturbance=1.0).name == "seen-recovery-n15-seed0"


@pytest.mark.slow
def test_recording_reproduces_the_shipped_dataset(shipped, recorded):
    """Same CPU family and versions as the manifest: bit for bit; elsewhere: within tolerance."""
    stdout, stderr, ds = recorded
    man = shipped.manifest
    cmp = compare_demos(ds, load_demos(shipped.path))
    same_family = {k: machine_family().get(k) for k in ("vendor", "family", "numpy_simd")} == {
        k: man["cpu"].get(k) for k in ("vendor", "family", "numpy_simd")
    }
    libs = ("numpy", "mujoco", "libc")
    same_versions = all(library_versions()[k] == man["libraries"].get(k) for k in libs)
    if same_family and same_versions:
        assert cmp.status == BIT_IDENTICAL and ds.sha256 == shipped.sha256
    else:
        assert cmp.status in (BIT_IDENTICAL, WITHIN_TOLERANCE), cmp.line()
    assert stdout.strip() == ds.sha256
    assert f"compared with the shipped data/demos/{shipped.name}" in stderr
    assert cmp.line() in stderr


def _perturbed(ds: DemoDataset, episode: int, step: int, col: int, by: float) -> DemoDataset:
    """A copy of a dataset with one state entry moved (and so another sha256)."""
    eps = [{k: v.copy() for k, v in e.items()} for e in ds.episodes]
    eps[episode]["state"][step, col] += np.float32(by)
    return DemoDataset(episodes=eps, meta=ds.meta, sha256="0" * 64)


def test_compare_tells_tolerance_from_difference(shipped):
    ref = load_demos(shipped.path)
    names = ref.meta["state_names"]
    near = compare_demos(_perturbed(ref, 3, 40, 2, 2e-5), ref)
    assert near.status == WITHIN_TOLERANCE
    assert 1e-5 < near.max_abs_diff <= DEMOS_ATOL
    assert near.first_difference["episode"] == 3 and near.first_difference["step"] == 40
    assert near.first_difference["name"] == names[2]
    assert near.line().startswith("within tolerance (max abs difference")
    far = compare_demos(_perturbed(ref, 5, 7, 0, 0.01), ref)
    assert far.status == DIFFERENT and far.max_abs_diff > DEMOS_ATOL
    assert "episode 5 state at step 7" in far.line()
    short = DemoDataset([dict(e) for e in ref.episodes], ref.meta, "1" * 64)
    short.episodes[2] = {k: v[:-1] for k, v in short.episodes[2].items()}
    assert compare_demos(short, ref).status == DIFFERENT
    assert "episode 2" in compare_demos(short, ref).reason
    assert compare_demos(ref, ref).status == BIT_IDENTICAL


def test_locked_training_uses_the_shipped_copy_of_the_pin(shipped, tmp_path):
    assert demos_for_protocol(shipped.sha256, None) == shipped.path
    other = tmp_path / "other"
    shutil.copytree(shipped.path, other)
    assert demos_for_protocol(shipped.sha256, other) == other  # the same bytes elsewhere
    (other / "episode_000.npz").write_bytes(b"x" + (other / "episode_000.npz").read_bytes())
    with pytest.raises(MpregError, match="leave out --demos to train on the shipped copy"):
        demos_for_protocol(shipped.sha256, other)


def test_a_pin_mpreg_does_not_ship_is_refused_in_one_line():
    with pytest.raises(MpregError) as exc:
        demos_for_protocol(V3_PIN, None)
    msg = str(exc.value)
    assert "\n" not in msg and "96469f6c0a66" in msg and "does not ship" in msg
    assert "amendment" in msg and shipped_demos()[0].sha256[:12] in msg


def test_train_locked_without_demos_trains_on_the_shipped_files(shipped, tmp_path):
    """A protocol pinning the shipped sha256: `train --locked` needs no --demos and every
    registered checkpoint names the pinned dataset; study v3's pin: one error line."""
    from mpreg.cli.main import app
    from mpreg.ledger.protocol import load_protocol, lock
    from mpreg.ledger.store import Ledger

    text = data_path("protocols", "smoke.toml").read_text()
    assert 'demos_sha256 = "any"' in text
    pinned = text.replace('demos_sha256 = "any"', f'demos_sha256 = "{shipped.sha256}"', 1)
    url = f"sqlite:///{tmp_path / 'l.db'}"
    with Ledger.init(url) as lg:
        lock(lg, load_protocol(pinned))
    args = ["train", "--locked", "--ledger", url, "--out", str(tmp_path / "ck"),
            "--iterations", "2", "--deviation", "test: 2 iterations", "-q"]  # fmt: skip
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    with Ledger.open(url) as lg:
        cks = lg.checkpoints()
    assert cks and {c["demos_sha256"] for c in cks} == {shipped.sha256}

    v3 = pinned.replace(shipped.sha256, V3_PIN)
    url3 = f"sqlite:///{tmp_path / 'v3.db'}"
    with Ledger.init(url3) as lg:
        lock(lg, load_protocol(v3))
    res = CliRunner().invoke(app, ["train", "--locked", "--ledger", url3, "-q",
                                   "--out", str(tmp_path / "ck3")])  # fmt: skip
    assert res.exit_code != 0
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "96469f6c0a66" in lines[0] and "Traceback" not in res.output
