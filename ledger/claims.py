"""Slot claims: who runs a slot, and whether that runner is still alive.

A runner claims each slot (a ``slot_claims`` row, written in one serialised write transaction
that first checks the slot has no trial and no live claim) before it runs it, so any number of
runners on one schedule run each slot exactly once. A claim is *live* while the claiming
process runs: a claim made on this host is checked directly (pid and process start time, so a
reused pid is not mistaken for the claimant); a claim made on another host cannot be checked
from here and counts as live unless the user says its runner is gone (``reclaim``).

"This host" means the same kernel and the same process namespace, not the same host name: a
claimant signs its claims ``HOSTNAME@MACHINE`` (``machine_id``: a hash of the kernel's boot id
and the pid namespace), so a runner in a container that shares the host name, whose pids mean
other processes here, is another host (its claims are live until ``reclaim``), and a claim
from before this machine rebooted is not checked against today's processes. With
``reclaim``, a claim from this host whose process start time was not recorded counts as gone
(its pid alone cannot tell the claimant from a process that reused it).
"""

from __future__ import annotations

import hashlib
import os
import socket
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any


def machine_id() -> str | None:
    """What tells this kernel and pid namespace apart from any other (12 hex digits): a hash
    of the boot id and the pid namespace's id; None where /proc does not give them."""
    try:
        with open("/proc/sys/kernel/random/boot_id", encoding="ascii") as f:
            boot = f.read().strip()
        ns = os.readlink("/proc/self/ns/pid")
    except OSError:
        return None
    return hashlib.sha256(f"{boot}|{ns}".encode()).hexdigest()[:12]


def host_name() -> str:
    """How this process's claims name their host: ``HOSTNAME@MACHINE`` (``machine_id``), or the
    host name alone where the machine id is unknown; fits the 128-character column."""
    mid = machine_id()
    name = socket.gethostname()[: 128 - 13]
    return f"{name}@{mid}" if mid else name


def process_start(pid: int) -> str | None:
    """The start time of process ``pid`` (Linux: clock ticks since boot), None if unknown."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    if len(fields) < 20 or fields[0] in ("Z", "X"):  # a zombie has finished
        return None
    return fields[19]


def process_alive(pid: int, start: str | None) -> bool:
    """Whether the process that had ``pid`` (and start time ``start``, when known) still runs."""
    if pid <= 0:
        return False
    if start is not None and os.path.isdir("/proc"):
        return process_start(pid) == start
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user
        return True
    except (OverflowError, ValueError):
        return False
    return True


@dataclass(frozen=True)
class Claimant:
    """A runner session as it signs its claims: host, process, and a token unique to it."""

    host: str
    pid: int
    pid_start: str | None = None
    token: str = field(default_factory=lambda: uuid.uuid4().hex)

    @classmethod
    def current(cls) -> Claimant:
        """This process, with a fresh session token."""
        pid = os.getpid()
        return cls(host=host_name(), pid=pid, pid_start=process_start(pid))

    def row(self) -> dict[str, Any]:
        """The claimant's columns of a ``slot_claims`` row."""
        return {"host": self.host, "pid": self.pid, "pid_start": self.pid_start,
                "token": self.token}  # fmt: skip


def claim_is_live(claim: Mapping[str, Any], me: Claimant, reclaim: bool = False) -> bool:
    """Whether ``claim`` still holds its slot, as seen by runner ``me``.

    Our own claims are live; a claim from this host (same kernel and pid namespace:
    ``host_name``) is live while its process runs, or, with ``reclaim``, only if its process
    start time was recorded and matches; a claim from another host is live unless
    ``reclaim`` (the user states those runners are gone).
    """
    if claim["token"] == me.token:
        return True
    if claim["host"] == me.host:
        if reclaim and claim["pid_start"] is None:
            return False  # the user states its runner is gone; its pid alone cannot tell
        return process_alive(int(claim["pid"]), claim["pid_start"])
    return not reclaim
