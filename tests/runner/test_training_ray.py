"""`mpreg train --locked --executor ray` on a real two-node Ray cluster on this machine (a head
and a worker node, each a raylet of its own with one CPU): every training of the protocol
runs as a Ray task, on both nodes, and is registered exactly once.

The cluster is addressed as 127.0.0.1:PORT; Ray itself rewrites a loopback address to the
host's own interface address (its nodes register there: a multi-node cluster cannot keep
127.0.0.1 as node IP without `RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`, which refuses a second
node), so the traffic never leaves the machine."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import Counter

import pytest

from mpreg.ledger.protocol import load_protocol, lock
from mpreg.ledger.store import Ledger
from mpreg.ledger.training_claims import training_claims

from .conftest import fast_protocol_text

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
       "RAY_USAGE_STATS_ENABLED": "0"}  # fmt: skip
# one Ray cluster at a time under pytest-xdist (`make test`): the Ray tests share one worker
pytestmark = [pytest.mark.xdist_group("ray"), pytest.mark.slow]


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def cluster():
    """`ray start --head` and `ray start --address` (a worker node), each its own raylet with
    one CPU, in their own process groups (ended here; `ray stop` would end every Ray)."""
    import shutil
    import tempfile
    import time

    port = _free_port()
    address = f"127.0.0.1:{port}"
    temp = tempfile.mkdtemp(prefix="rt", dir="/tmp")  # Ray's socket paths must stay short
    ray = [sys.executable, "-m", "ray.scripts.scripts", "start", "--block", "--num-cpus=1",
           "--disable-usage-stats"]  # fmt: skip
    head = subprocess.Popen([*ray, "--head", f"--port={port}", "--include-dashboard=false",
                             f"--temp-dir={temp}"], env=ENV, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    procs = [head]
    try:
        probe = [sys.executable, "-c", "import ray, sys; ray.init(address=sys.argv[1]); "
                 "print(len([n for n in ray.nodes() if n['Alive']]))"]  # fmt: skip
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            r = subprocess.run([*probe, address], capture_output=True, text=True, env=ENV,
                               timeout=120)  # fmt: skip
            if r.returncode == 0:
                break
            time.sleep(2)
        procs.append(subprocess.Popen([*ray, f"--address={address}"], env=ENV,
                                      start_new_session=True, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL))  # fmt: skip
        while time.monotonic() < deadline:
            r = subprocess.run([*probe, address], capture_output=True, text=True, env=ENV,
                               timeout=120)  # fmt: skip
            if r.returncode == 0 and r.stdout.strip().endswith("2"):
                break
            time.sleep(2)
        else:
            pytest.fail("the two-node Ray cluster did not come up")
        yield address
    finally:
        for p in reversed(procs):  # the worker node first, then the head
            _stop_node(p)
        shutil.rmtree(temp, ignore_errors=True)


def _stop_node(proc: subprocess.Popen) -> None:
    """End one `ray start --block` node: SIGTERM to that process alone, which drains the node
    through the GCS and then ends its raylet, agents and workers (about a second); whatever of
    its process group is still there after that is killed. Signalling the whole group at once
    killed the GCS too, so the drain waited 30 s for a GCS that was gone."""
    import signal

    proc.terminate()
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def test_ray_cluster_trains_every_run_once(cluster, tmp_path):
    from mpreg.sim.demos import record_demos

    demos = tmp_path / "demos"
    record_demos(demos, n=2, seed=0)
    url = f"sqlite:///{tmp_path / 'l.db'}"
    with Ledger.init(url) as lg:
        pid = lock(lg, load_protocol(fast_protocol_text())).id
    args = [sys.executable, "-m", "mpreg.cli", "train", "--locked", "--demos", str(demos),
            "--ledger", url, "--out", str(tmp_path / "ck"), "--iterations", "3", "--deviation",
            "test", "--executor", "ray", "--ray-address", cluster, "--num-cpus", "1",
            "--ensemble", "1", "-q"]  # fmt: skip
    res = subprocess.run(args, capture_output=True, text=True, env=ENV, timeout=400)
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    with Ledger.open(url) as lg:
        assert lg.verify().ok
        cks = lg.checkpoints()
        claims = training_claims(lg, pid)
    assert len(cks) == 5 and set(
        Counter((c["setting"], c["training_seed"]) for c in cks).values()
    ) == {1}
    assert len(claims) == 5 and len({c["token"] for c in claims}) == 1  # the driver claims
    assert sorted(int(i) for i in res.stdout.split()) == sorted(c["id"] for c in cks)
    probe = ("import ray, sys, json; ray.init(address=sys.argv[1]); print(json.dumps("
             "[n['Resources'].get('CPU') for n in ray.nodes() if n['Alive']]))")  # fmt: skip
    r = subprocess.run([sys.executable, "-c", probe, cluster], capture_output=True, text=True,
                       env=ENV, timeout=120)  # fmt: skip
    assert json.loads(r.stdout.strip().splitlines()[-1]) == [1.0, 1.0]  # two nodes, 1 CPU each
