"""A solo training stays byte-for-byte what it was before ensembles existed.

Pinned on this project's torch build (CPU, one thread, on the reference kernels that
tests/conftest.py sets: AVX-512 kernels train other bytes): the sha256 of the smoke run's final
EMA tensors and of its meta (without the software and library version fields, which change
with every release). Pinned before `policy/ensemble.py` was written; if a torch upgrade moves
these, the upgrade re-pins them in its own commit, never a change to training.
"""

from __future__ import annotations

import hashlib
import json

from mpreg.policy.checkpoint import read_checkpoint
from mpreg.policy.config import preset
from mpreg.policy.train import train

SOLO_TENSORS_SHA256 = "37e4e5f439a17aaec85e681ca4c0f59b594b4a3d591632212bafffb6e3d3d7d2"
SOLO_META_SHA256 = "e856c6e1dbe09446f707646d95104d67e3c657cab17bfc299b1d318d5c88e858"


def test_solo_smoke_checkpoint_is_pinned(demos, tmp_path):
    res = train(preset("smoke"), demos, tmp_path, "full", seed=3, progress=False)
    ck = read_checkpoint(res.checkpoint)
    h = hashlib.sha256()
    for k in sorted(ck["state_dict"]):
        h.update(k.encode())
        h.update(ck["state_dict"][k].numpy().tobytes())
    meta = {
        k: v
        for k, v in ck["meta"].items()
        if k not in ("software_version", "versions", "libraries")
    }
    assert h.hexdigest() == SOLO_TENSORS_SHA256
    assert hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest() == (
        SOLO_META_SHA256
    )
