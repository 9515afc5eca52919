"""Where trials execute: in this process, a local process pool, or a Ray cluster.

Every executor yields ``(spec, record)`` in plan order, whatever order trials finish in, so the
ledger's trial order follows the schedule. ``submit_hook`` runs in the parent just before a
spec is handed out (the session uses it to claim the slot and mark it started); when it returns
False the spec is skipped (another runner has it). A pool keeps exactly as many trials running
as it has workers and hands out the next one as soon as any finishes, so a handed-out trial
starts at once and no worker waits for an older trial; ``terminate()`` ends the workers at
once (the session calls it on SIGTERM or a second Ctrl-C).
"""

from __future__ import annotations

import multiprocessing as mp
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

from mpreg.ledger.errors import MpregError
from mpreg.runner.plan import TrialSpec

TrialFn = Callable[[TrialSpec], dict[str, Any]]
Hook = Callable[[TrialSpec], bool | None]  # False: skip this spec


class Executor(ABC):
    """Base: run ``fn`` over specs, yielding results in plan order; ``stop()`` drains."""

    def __init__(self) -> None:
        self._stopping = False

    def stop(self) -> None:
        """Hand out no more specs; those in flight still finish and are yielded."""
        self._stopping = True

    @abstractmethod
    def run(
        self, specs: Sequence[TrialSpec], fn: TrialFn, submit_hook: Hook | None = None
    ) -> Iterator[tuple[TrialSpec, dict[str, Any]]]:
        """Yield (spec, record) for each spec, in plan order."""

    def close(self) -> None:  # noqa: B027 - optional hook, nothing to release by default
        """Release workers."""

    def terminate(self) -> None:
        """Stop at once: end the workers and what they run (default: ``close``)."""
        self.close()


class SerialExecutor(Executor):
    """Trials one after another in this process (the default for real-robot runs)."""

    def run(self, specs, fn, submit_hook=None):
        for spec in specs:
            if self._stopping:
                return
            if submit_hook and submit_hook(spec) is False:
                continue
            yield spec, fn(spec)


class _WindowedExecutor(Executor):
    """Keeps ``window`` trials running and yields them in plan order as they complete.

    A new trial is handed out as soon as any running one finishes (so no worker idles while
    an older trial is still running); finished results wait, at most ``4 * window`` of them,
    until everything before them is yielded.
    """

    window: int

    @abstractmethod
    def _submit(self, fn: TrialFn, spec: TrialSpec) -> Any:
        """Start one trial; return a handle."""

    @abstractmethod
    def _result(self, handle: Any) -> dict[str, Any]:
        """Wait for a handle's record."""

    @abstractmethod
    def _done(self, handle: Any) -> bool:
        """Whether a handle's trial has finished (without waiting)."""

    @abstractmethod
    def _wait_any(self, handles: list[Any]) -> None:
        """Wait until at least one of the handles has finished."""

    def run(self, specs, fn, submit_hook=None):
        queue: deque[tuple[TrialSpec, Any]] = deque()
        self._queue = queue  # what is in flight, for terminate()
        it = iter(specs)
        exhausted = False
        cap = 4 * self.window
        while True:
            running = sum(not self._done(h) for _, h in queue)
            while not exhausted and not self._stopping and running < self.window:
                if len(queue) >= cap:
                    break
                spec = next(it, None)
                if spec is None:
                    exhausted = True
                    break
                if submit_hook and submit_hook(spec) is False:
                    continue
                queue.append((spec, self._submit(fn, spec)))
                running += 1
            if not queue:
                return
            spec, handle = queue[0]
            more = not exhausted and not self._stopping and len(queue) < cap
            if not self._done(handle) and more:
                self._wait_any([h for _, h in queue if not self._done(h)])
                continue  # a worker is free: hand out the next trial first
            queue.popleft()
            yield spec, self._result(handle)


class ProcessExecutor(_WindowedExecutor):
    """A local pool of worker processes (spawned: torch and fork do not mix)."""

    def __init__(self, workers: int) -> None:
        super().__init__()
        from mpreg.runner.sim_trial import init_worker

        self.window = max(1, workers)  # no queue: a trial handed out (and started) runs now
        self._pool = ProcessPoolExecutor(
            max_workers=max(1, workers), mp_context=mp.get_context("spawn"), initializer=init_worker
        )

    def _submit(self, fn, spec) -> Future:
        return self._pool.submit(fn, spec)

    def _result(self, handle: Future) -> dict[str, Any]:
        return handle.result()

    def _done(self, handle: Future) -> bool:
        return handle.done()

    def _wait_any(self, handles: list[Future]) -> None:
        wait(handles, return_when=FIRST_COMPLETED)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def terminate(self) -> None:
        procs = list((self._pool._processes or {}).values())
        for p in procs:
            p.terminate()
        for p in procs:
            p.join(5)
            if p.is_alive():
                p.kill()
                p.join(5)
        self._pool.shutdown(wait=False, cancel_futures=True)


class RayExecutor(_WindowedExecutor):
    """Trials as Ray tasks: ``address`` joins an existing cluster, None starts a local one.

    Each task asks Ray for ``num_cpus`` CPUs (and runs that many torch threads) and
    ``num_gpus`` GPUs (trainings on ``cuda``).
    """

    def __init__(
        self,
        address: str | None = None,
        workers: int | None = None,
        num_cpus: float = 1,
        num_gpus: float = 0,
    ) -> None:
        super().__init__()
        try:
            import ray
        except ModuleNotFoundError:
            raise MpregError("--executor ray needs Ray: pip install 'mpreg[ray]'") from None
        self._ray = ray
        self._owns = not ray.is_initialized()
        if self._owns:
            kwargs: dict[str, Any] = {
                # "local": always a fresh instance, never a cluster that `ray start` left on
                # this machine (ray.init() with no address attaches to one it finds).
                "address": address or "local",
                "log_to_driver": False,
                "include_dashboard": False,
            }
            if address is None and workers:
                kwargs["num_cpus"] = workers
            try:
                ray.init(**kwargs)
            except (ConnectionError, RuntimeError) as exc:
                raise MpregError(f"cannot reach the Ray cluster at {address}: {exc}") from None
        cpus = int(ray.cluster_resources().get("CPU", 1) // max(num_cpus, 1e-9))
        self.window = max(1, workers or cpus)
        threads = max(1, int(num_cpus))
        self._remote = ray.remote(num_cpus=num_cpus, num_gpus=num_gpus)(_ray_trial)
        self._threads = threads

    def _submit(self, fn, spec):
        return self._remote.remote(fn, spec, self._threads)

    def _result(self, handle) -> dict[str, Any]:
        return self._ray.get(handle)

    def _done(self, handle) -> bool:
        return bool(self._ray.wait([handle], timeout=0)[0])

    def _wait_any(self, handles: list[Any]) -> None:
        self._ray.wait(handles, num_returns=1)

    def close(self) -> None:
        if self._owns:
            self._ray.shutdown()

    def terminate(self) -> None:
        self._stopping = True
        for _spec, handle in list(getattr(self, "_queue", ())):
            try:
                self._ray.cancel(handle, force=True)  # ends the worker running it
            except Exception:  # noqa: BLE001 - already finished or gone: nothing to end
                continue
        self.close()


def _ray_trial(fn: TrialFn, spec: TrialSpec, threads: int = 1) -> dict[str, Any]:
    import torch

    torch.set_num_threads(threads)
    return fn(spec)


def make_executor(kind: str, workers: int, address: str | None = None) -> Executor:
    """An executor by name: ``serial``, ``process`` (the default for sim) or ``ray``."""
    if kind == "serial" or (kind == "process" and workers <= 1):
        return SerialExecutor()
    if kind == "process":
        return ProcessExecutor(workers)
    if kind == "ray":
        return RayExecutor(address, workers)
    raise MpregError(f"unknown executor {kind!r} (serial, process, ray)")
