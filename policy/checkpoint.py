"""Policy checkpoints: what a trial names exactly, and the runner that executes one.

A policy checkpoint is one ``torch.save`` file (a dict, loadable with ``weights_only=True``):

    {"format": "mpreg-policy/1",
     "meta": {setting, weights{bc,jerk,curvature,generic,eqv}, training_seed, demos_sha256,
              iterations, config (TrainConfig as a dict), normalization{state, action},
              layout{names, ee_pos, groups}, state_dim, obs_mode, software_version,
              libraries{python, libc, mpreg, numpy, mujoco, torch, scipy}, loss_history [...]},
     "state_dict": EMA weights (normalisation buffers included)}

It holds no timestamps, so the same training (same seed, data and config) yields the same
bytes and the same sha256. Training state for resuming (`last.pt`) is a separate file.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from mpreg.ledger.errors import MpregError, one_line
from mpreg.ledger.version import (
    library_versions,
    software_version,  # noqa: F401 - one place, re-exported
)

FORMAT = "mpreg-policy/1"


def checkpoint_sha256(path: str | Path) -> str:
    """sha256 of a checkpoint file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def atomic_save(obj: Any, path: Path) -> None:
    """torch.save to a temporary file, then rename (an interruption never leaves half a file)."""
    import torch

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def save_policy(path: Path, model: Any, meta: dict[str, Any]) -> str:
    """Write a policy checkpoint (EMA model + meta); returns its sha256.

    The meta is canonicalised through JSON first: pickle memoises shared objects by
    identity, so equal-but-differently-shared metas (e.g. after a resume) would otherwise
    give different bytes. The library versions that made it are recorded in
    ``meta["libraries"]`` (kept when the meta already carries them).
    """
    meta = json.loads(
        json.dumps({**meta, "libraries": meta.get("libraries") or library_versions()})
    )
    sd = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    atomic_save({"format": FORMAT, "meta": meta, "state_dict": sd}, path)
    return checkpoint_sha256(path)


def load_plain(path: str | Path, what: str = "checkpoint") -> Any:
    """``torch.load`` that only ever rebuilds tensors and plain data (``weights_only=True``).

    The one way the project reads a torch file: a file whose pickle names any other callable
    (a crafted ``__reduce__``) is refused before anything in it runs, with one line naming it.
    """
    import pickle

    import torch

    p = Path(path)
    if not p.is_file():
        raise MpregError(f"{what} not found: {p}")
    try:
        return torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"GLOBAL (\S+)", str(exc))
        if found:
            raise MpregError(
                f"refused to load {what} {p}: it asks to call {found.group(1)}, not only to "
                "rebuild tensors and plain data; nothing in it was executed"
            ) from None
        raise MpregError(
            f"cannot read {what} {p}: not a torch file of tensors and plain data"
        ) from None
    except Exception as exc:  # noqa: BLE001 - any unreadable file is bad input
        raise MpregError(f"cannot read {what} {p}: {one_line(exc, 200, ellipsis=True)}") from None


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """A policy checkpoint's dict (format checked); see `load_plain` for what is refused."""
    p = Path(path)
    ck = load_plain(p, "checkpoint")
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise MpregError(f"{p} is not an mpreg policy checkpoint")
    return ck


def build_model(meta: dict[str, Any]) -> Any:
    """Rebuild the (untrained) network described by a checkpoint's meta."""
    from mpreg.policy.config import TrainConfig
    from mpreg.policy.data import MinMax, StateLayout
    from mpreg.policy.model import DiffusionPolicy

    cfg = TrainConfig.from_dict(meta["config"])
    norm = meta["normalization"]
    return DiffusionPolicy(
        cfg.policy,
        cfg.reg,
        StateLayout.from_dict(meta["layout"]),
        MinMax.from_dict(norm["state"]),
        MinMax.from_dict(norm["action"]),
    )


class PolicyRunner:
    """Executes a trained policy step by step, as the trial runner needs.

    ``act(obs)`` keeps the last ``obs_horizon`` observations (the first is repeated at an
    episode's start) and a queue of actions: when the queue is empty it samples one chunk of
    ``pred_horizon`` actions by DDIM and queues the first ``action_horizon``. ``obs`` is the
    env's observation dict: ``state`` (float32 vector, the full state the demonstrations
    recorded) and, for image policies, ``image`` (uint8 H×W×3). Sampling noise comes from a
    generator seeded in `reset`, so an episode is deterministic given its seed.
    """

    def __init__(
        self,
        model: Any,
        meta: dict[str, Any],
        device: str = "cpu",
        num_inference_steps: int | None = None,
    ) -> None:
        import torch

        from mpreg.policy.config import TrainConfig

        self.model = model.to(device).eval()
        self.meta = meta
        self.device = device
        cfg = TrainConfig.from_dict(meta["config"]).policy
        self.cfg = cfg
        self.num_inference_steps = num_inference_steps or cfg.num_inference_steps
        self.state_sel = list(meta["state_indices"])
        self._gen = torch.Generator()
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: clear the history and the action queue, reseed the sampler."""
        self._gen.manual_seed(0 if seed is None else int(seed))
        self._states: deque[np.ndarray] = deque(maxlen=self.cfg.obs_horizon)
        self._images: deque[np.ndarray] = deque(maxlen=self.cfg.obs_horizon)
        self._queue: deque[np.ndarray] = deque()

    def _push(self, obs: dict[str, Any]) -> None:
        state = np.asarray(obs["state"], dtype=np.float32).reshape(-1)
        if state.shape[0] != self.meta["state_dim"]:
            raise MpregError(
                f"observation state has {state.shape[0]} entries, the policy "
                f"was trained on {self.meta['state_dim']}"
            )
        self._states.append(state[self.state_sel])
        if self.cfg.obs_mode == "image":
            if obs.get("image") is None:
                raise MpregError("this policy needs image observations (obs['image'])")
            self._images.append(np.asarray(obs["image"], dtype=np.uint8))
        while len(self._states) < self.cfg.obs_horizon:
            self._states.appendleft(self._states[0])
            if self._images:
                self._images.appendleft(self._images[0])

    def predict_chunk(self) -> np.ndarray:
        """Sample a full raw action chunk (pred_horizon, 11) from the current history."""
        import torch

        obs = torch.from_numpy(np.stack(self._states)[None])
        image = None
        if self.cfg.obs_mode == "image":
            image = torch.from_numpy(np.stack(self._images)[None])
        chunk = self.model.sample(obs, image, self._gen, self.num_inference_steps)
        return chunk[0].cpu().numpy().astype(np.float32)

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        """The next action (11,) float32 for this observation."""
        self._push(obs)
        if not self._queue:
            chunk = self.predict_chunk()
            self._queue.extend(chunk[: self.cfg.action_horizon])
        return self._queue.popleft()


def load_policy(
    path: str | Path, device: str = "cpu", num_inference_steps: int | None = None
) -> PolicyRunner:
    """Load a policy checkpoint into a `PolicyRunner` (``.meta`` is the checkpoint's meta)."""
    ck = read_checkpoint(path)
    meta = dict(ck["meta"])
    model = build_model(meta)
    model.load_state_dict(ck["state_dict"])
    meta["sha256"] = checkpoint_sha256(path)
    meta["path"] = str(path)
    return PolicyRunner(model, meta, device, num_inference_steps)
