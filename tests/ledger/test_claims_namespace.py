"""Claim liveness across PID namespaces (issue 22, cause 6): a runner in another pid namespace
(a container) with the same host name holds its slot while it lives, whatever process its pid
names here; a same-host claim with no recorded start time and a live pid is freed by
``reclaim``. The namespace case runs a real second namespace (``unshare --pid``: root)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest
from hypothesis import given
from hypothesis import strategies as st

from mpreg.ledger.claims import Claimant, claim_is_live, host_name, process_start
from mpreg.ledger.store import Ledger


def _scheduled(url: str) -> list[int]:
    with Ledger.init(url) as lg:
        pid = lg.lock_protocol("p\n", "d" * 64, "t", "1", ["full"], ["seen"])
        lg.add_slots(pid, [
            {"position": i, "block": 0, "setting": "full", "condition": "seen", "replicate": 0,
             "training_run": 0, "blind_code": f"B{i}", "trial_seed": i} for i in range(2)
        ])  # fmt: skip
        return [s["id"] for s in lg.slots(pid)]


CLAIMER = """
import sys
from mpreg.ledger.claims import Claimant
from mpreg.ledger.store import Ledger
with Ledger.open(sys.argv[1]) as lg:
    me = Claimant.current()
    ok = lg.claim_slot(int(sys.argv[2]), me)
print("claimed" if ok else "refused", me.host, me.pid, flush=True)
sys.stdin.read()  # hold the claim until the parent closes stdin
"""


def test_a_runner_in_another_pid_namespace_keeps_its_slot(sqlite_url):
    if shutil.which("unshare") is None or os.geteuid() != 0:
        pytest.skip("a second pid namespace needs unshare and root")
    probe = subprocess.run(["unshare", "--pid", "--fork", "--mount-proc", "true"],
                           capture_output=True)  # fmt: skip
    if probe.returncode != 0:
        pytest.skip(f"unshare --pid is not allowed here: {probe.stderr!r}")
    slot, _ = _scheduled(sqlite_url)
    child = subprocess.Popen(
        ["unshare", "--pid", "--fork", "--mount-proc", sys.executable, "-c", CLAIMER,
         sqlite_url, str(slot)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        said, their_host, their_pid = child.stdout.readline().split()
        assert said == "claimed"
        me = Claimant.current()
        with Ledger.open(sqlite_url) as lg:
            assert not lg.claim_slot(slot, me)  # its live claim holds (was run twice)
            pid = lg.latest_protocol()["id"]
            assert slot in lg.held_slots(pid, me)
            assert slot not in lg.interrupted_slots(pid, me)
        assert their_host.split("@")[0] == me.host.split("@")[0]  # the same host name
        assert their_host != me.host  # but another namespace
    finally:
        child.stdin.close()
        child.wait(timeout=60)
    with Ledger.open(sqlite_url) as lg:  # gone: still unknowable from here until --reclaim
        assert not lg.claim_slot(slot, Claimant.current())
        assert lg.claim_slot(slot, Claimant.current(), reclaim=True)


def test_a_same_host_claim_without_start_time_is_freed_by_reclaim(sqlite_url):
    slot, _ = _scheduled(sqlite_url)
    alive = os.getppid()  # a live process that is not the claimant
    ghost = Claimant(host=host_name(), pid=alive, pid_start=None, token="ghost")
    with Ledger.open(sqlite_url) as lg:
        assert lg.claim_slot(slot, ghost)
        me = Claimant.current()
        assert not lg.claim_slot(slot, me)  # its pid is alive: held
        assert lg.claim_slot(slot, me, reclaim=True)  # the user states it is gone


_me = Claimant(host="h@abc", pid=os.getpid(), pid_start=process_start(os.getpid()), token="me")


@given(
    same_host=st.booleans(),
    pid_alive=st.booleans(),
    start=st.sampled_from(["match", "other", None]),
    reclaim=st.booleans(),
)
def test_liveness_rule(same_host, pid_alive, start, reclaim):
    """The rule, for every combination: another host's claim is live unless reclaim; a
    same-host claim is live iff its process runs with the recorded start time, or (no start
    time recorded) its pid runs and no reclaim."""
    pid = os.getpid() if pid_alive else 2**22 + 12345
    recorded = {"match": process_start(pid) if pid_alive else "1", "other": "1", None: None}[start]
    claim = {"token": "them", "host": "h@abc" if same_host else "h@def", "pid": pid,
             "pid_start": recorded}  # fmt: skip
    if not same_host:
        want = not reclaim
    elif recorded is None:
        want = pid_alive and not reclaim
    else:
        want = pid_alive and start == "match"
    assert claim_is_live(claim, _me, reclaim) is want
