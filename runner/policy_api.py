"""The policy interface: how a policy trained anywhere (LeRobot, diffusion_policy, a lab's own
code) runs mpreg's locked, blinded schedule and logs its trials in the ledger.

A **policy** is any object with two methods::

    reset(seed: int) -> None
        Start an episode. Seed every random draw from ``seed`` (so a trial is reproducible)
        and clear observation history and queued actions.
    act(obs: dict[str, numpy.ndarray]) -> numpy.ndarray
        ``obs`` is the env's observation: ``state`` (float32, names in the env's
        ``state_names``, the layout of ``mpreg.sim.observation``) and, under image
        observations, ``image`` (uint8 H x W x 3, eye-in-hand camera). Return either one
        action ``(11,)`` or an action chunk ``(k, 11)`` in the 11-D layout of
        ``mpreg.sim.spaces`` (translation increment in m, 6-D rotation increment, gripper,
        compliance). A chunk is executed in order, one action per policy step, before ``act``
        is called again (receding-horizon execution, as Diffusion Policy does).

An optional attribute ``obs_mode`` (``"state"`` or ``"image"``) says what the policy reads; it is
recorded with the checkpoint and ``mpreg replicate check`` compares it with the protocol's.

A **factory** builds the policy from its checkpoint file: ``factory(checkpoint_path: str) ->
policy``, named ``package.module:attr`` (importable) or ``/path/to/file.py:attr``. Loading is
the factory's job; it must not execute code from the checkpoint (``torch.load(...,
weights_only=True)``, safetensors, plain arrays). The shipped worked example is
``examples/torch_policy_adapter.py`` (a plain PyTorch module from a ``state_dict``).

``mpreg run --policy FACTORY --checkpoint FILE --setting S [--training-run N]`` registers the
file's sha256 as the checkpoint of that setting and training run (`Ledger.register_checkpoint`,
with the protocol's weights and ``config = {"interface": INTERFACE, "factory": FACTORY, ...}``)
and runs the locked schedule in its order: the slots of that cell under the foreign policy,
every other slot under its mpreg checkpoint (a study may mix them; to register a file without
running, add ``--limit 0``). `mpreg run` without ``--policy`` leaves the foreign cells' slots
out (running them later breaks the randomised order, and `replicate check` says so). The trials
are logged exactly like mpreg's (same runner, record, blinding, claims); only the checkpoint
row says what ran.
"""

from __future__ import annotations

import importlib
import importlib.util
from collections import deque
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from mpreg.ledger.errors import MpregError

INTERFACE = "mpreg-policy/1"
ACTION_DIM = 11  # mpreg.sim.spaces.ACTION_DIM (not imported: keep this module light)


class Policy(Protocol):
    """What a foreign policy implements (see the module docstring)."""

    def reset(self, seed: int) -> None:
        """Start an episode seeded by ``seed``."""

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """One action (11,) or a chunk (k, 11) for this observation."""


def normalise_factory(ref: str) -> str:
    """The canonical spelling of a factory reference (a file path made absolute), so the
    ledger records one name for one factory whichever directory it was given from."""
    ref = str(ref).strip()
    mod, sep, attr = ref.rpartition(":")
    if not sep or not mod or not attr.isidentifier():
        raise MpregError(f"--policy must be MODULE:FACTORY or FILE.py:FACTORY, not {ref!r}")
    if mod.endswith(".py"):
        path = Path(mod).expanduser().resolve()
        if not path.is_file():
            raise MpregError(f"policy file not found: {path}")
        return f"{path}:{attr}"
    if not all(part.isidentifier() for part in mod.split(".")):
        raise MpregError(f"--policy module {mod!r} is not a Python module name")
    return f"{mod}:{attr}"


def load_factory(ref: str) -> Any:
    """Import a factory named ``module:attr`` or ``file.py:attr``; MpregError if it cannot."""
    ref = normalise_factory(ref)
    mod_name, _, attr = ref.rpartition(":")
    try:
        if mod_name.endswith(".py"):
            key = "mpreg_foreign_policy_" + str(abs(hash(mod_name)))
            spec = importlib.util.spec_from_file_location(key, mod_name)
            if spec is None or spec.loader is None:
                raise MpregError(f"cannot import policy file {mod_name}")
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
        else:
            module = importlib.import_module(mod_name)
    except MpregError:
        raise
    except Exception as exc:  # noqa: BLE001 - any import failure is bad input, said in one line
        why = " ".join(str(exc).split()) or type(exc).__name__
        raise MpregError(f"cannot import policy {ref}: {why}") from None
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise MpregError(f"policy {ref}: {attr!r} is not a callable in {mod_name}")
    return factory


class ChunkedPolicy:
    """Runs a foreign policy one action per env step: queues a returned chunk, checks shapes.

    A malformed return (wrong shape, not numeric) raises MpregError naming the factory; a
    non-finite action is passed on, and the env aborts the trial as ``invalid_action``, as it
    does for mpreg's policy.
    """

    def __init__(self, policy: Any, factory: str) -> None:
        for name in ("reset", "act"):
            if not callable(getattr(policy, name, None)):
                raise MpregError(f"policy {factory} has no {name}() method (runner.policy_api)")
        self.policy = policy
        self.factory = factory
        self.obs_mode = getattr(policy, "obs_mode", None)
        self._queue: deque[np.ndarray] = deque()

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: clear the queue, reset the foreign policy with the trial seed."""
        self._queue.clear()
        self.policy.reset(0 if seed is None else int(seed))

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The next action (11,) float32: from the queue, else a new call to ``act``."""
        if not self._queue:
            raw = self.policy.act(obs)
            try:
                out = np.asarray(raw, dtype=np.float32)
            except (TypeError, ValueError):
                raise MpregError(
                    f"policy {self.factory} returned a non-numeric action ({type(raw).__name__})"
                ) from None
            if out.ndim == 1:
                out = out[None]
            if out.ndim != 2 or out.shape[1] != ACTION_DIM or out.shape[0] < 1:
                raise MpregError(
                    f"policy {self.factory} returned shape {tuple(out.shape)}; expected "
                    f"({ACTION_DIM},) or (k, {ACTION_DIM})"
                )
            self._queue.extend(out)
        return self._queue.popleft()


def build_policy(factory: str, checkpoint_path: str) -> ChunkedPolicy:
    """Import ``factory``, build its policy from the checkpoint file, wrap it for the runner."""
    ref = normalise_factory(factory)
    make = load_factory(ref)
    try:
        policy = make(str(checkpoint_path))
    except MpregError:
        raise
    except Exception as exc:  # noqa: BLE001 - a factory that fails on its file is bad input
        why = " ".join(str(exc).split()) or type(exc).__name__
        raise MpregError(f"policy {ref} could not load {checkpoint_path}: {why}") from None
    return ChunkedPolicy(policy, ref)


def checkpoint_policy(ck: dict[str, Any]) -> str | None:
    """The factory a registered checkpoint runs under (None: an mpreg checkpoint)."""
    cfg = ck.get("config")
    if isinstance(cfg, dict) and cfg.get("interface") == INTERFACE:
        return str(cfg.get("factory"))
    return None


def register_foreign_checkpoint(
    ledger: Any,
    factory: str,
    path: str | Path,
    setting: str,
    training_run: int = 0,
    demos_sha256: str | None = None,
    description: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Register a foreign policy's checkpoint file for one cell of the locked protocol.

    Checks the factory builds a policy from the file first (nothing is written if it cannot),
    then registers the file's sha256 with the setting, the training run's seed and the
    protocol's declared weights, like `mpreg train` does; returns the checkpoint row.
    """
    from mpreg.ledger.protocol import locked_protocol
    from mpreg.ledger.version import software_version
    from mpreg.policy.checkpoint import checkpoint_sha256

    ref = normalise_factory(factory)
    p = Path(path).expanduser().resolve()
    if not p.is_file():
        raise MpregError(f"checkpoint file not found: {p}")
    locked = locked_protocol(ledger)
    protocol = locked.protocol
    if setting not in protocol.setting_names:
        raise MpregError(
            f"setting {setting!r} is not in the locked protocol "
            f"(valid: {', '.join(protocol.setting_names)})"
        )
    runs = protocol.design.training_runs_per_setting
    if not 0 <= int(training_run) < runs:
        raise MpregError(f"--training-run must be within 0..{runs - 1} for this protocol")
    policy = build_policy(ref, str(p))
    obs_mode = policy.obs_mode or protocol.design.observation
    config: dict[str, Any] = {
        "interface": INTERFACE,
        "factory": ref,
        "policy": {"obs_mode": obs_mode},
        **({"description": description} if description else {}),
    }
    sha = checkpoint_sha256(p)
    cid = ledger.register_checkpoint(
        sha,
        setting,
        training_seed=protocol.training_seed(int(training_run)),
        demos_sha256=demos_sha256,
        weights=dict(protocol.setting(setting).weights),
        config=config,
        path=str(p),
        software_version=software_version(),
    )
    row = ledger.checkpoint(cid)
    if checkpoint_policy(row) != ref:
        raise MpregError(
            f"checkpoint {sha[:12]} is already registered to run under "
            f"{checkpoint_policy(row) or 'mpreg'}, not {ref}"
        )
    return row
