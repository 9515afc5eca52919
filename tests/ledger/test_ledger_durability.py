"""Concurrent writers and SIGKILL: no committed trial is lost and the chain stays valid."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

from mpreg.ledger.store import Ledger

N_PROC, PER_PROC = 4, 40


WRITER = """
import sys
from mpreg.ledger.store import Ledger
url, worker, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
with Ledger.open(url) as lg:
    for i in range(n):
        lg.append_trial({"setting": "neither", "condition": "pose", "seed": worker * 10000 + i,
                         "checkpoint": "e" * 64, "success": i % 3 == 0, "abort": False,
                         "runner": "sim"})
"""


def test_concurrent_appends_keep_one_chain(ledger_url):
    Ledger.init(ledger_url).close()
    procs = [
        subprocess.Popen([sys.executable, "-c", WRITER, ledger_url, str(w), str(PER_PROC)])
        for w in range(N_PROC)
    ]
    for p in procs:
        assert p.wait(timeout=180) == 0
    with Ledger.open(ledger_url) as lg:
        res = lg.verify()
        assert res.ok, res.message
        assert res.count == N_PROC * PER_PROC
        seeds = sorted(t["seed"] for t in lg.trials())
    assert seeds == sorted(w * 10_000 + i for w in range(N_PROC) for i in range(PER_PROC))


def test_sigkill_mid_stream_leaves_committed_trials(ledger_url):
    Ledger.init(ledger_url).close()
    script = textwrap.dedent(f"""
        import sys
        from mpreg.ledger.store import Ledger
        with Ledger.open({ledger_url!r}) as lg:
            for i in range(100000):
                lg.append_trial({{"setting": "full", "condition": "seen", "seed": i,
                                 "checkpoint": "f" * 64, "success": True, "abort": False}})
                print(i, flush=True)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    acknowledged = -1
    deadline = time.monotonic() + 60
    while acknowledged < 30 and time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        acknowledged = int(line)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert acknowledged >= 30
    with Ledger.open(ledger_url) as lg:
        res = lg.verify()
        assert res.ok, res.message
        # every append acknowledged before the kill was committed
        assert res.count >= acknowledged + 1
        seeds = [t["seed"] for t in lg.trials()]
    assert seeds == list(range(len(seeds)))
