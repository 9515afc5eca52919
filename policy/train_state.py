"""A training run's resumable state: the one place that lists what ``last.pt`` holds.

As diffusion_policy's workspace names its training state once, :class:`TrainingState` names
the nine parts of mpreg's: the run key a resume must match, the iteration reached, the
network and its EMA weights with the EMA's step, the AdamW and LR-schedule states, the
``torch.Generator`` state every random draw of training comes from, and the loss history.
Solo training (``policy.train``) and each ensemble member (``policy.ensemble``) save and
resume through it, so the two write the same file layout.

The file holds tensors, dicts, lists, numbers and strings only (the generator's state is a
uint8 tensor), so it loads with ``weights_only=True``: nothing in it runs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mpreg.ledger.errors import MpregError
from mpreg.policy.checkpoint import atomic_save, load_plain

LAST = "last.pt"


@dataclass
class TrainingState:
    """Everything a training needs to continue exactly where it stopped (``last.pt``)."""

    run_key: dict[str, Any]  # what identifies the run (policy.train.run_key, + ensemble mode)
    iteration: int  # iterations done
    model: dict[str, Any]  # the network's state_dict
    ema: dict[str, Any]  # the EMA network's state_dict
    ema_step: int  # the EMA's warm-up step
    optimizer: dict[str, Any]  # AdamW's state_dict
    scheduler: dict[str, Any]  # the LR schedule's state_dict
    generator: Any  # torch.Generator state (uint8 tensor)
    history: list[dict[str, float]] = field(default_factory=list)  # logged loss windows

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        """The file's keys, in the order they are written."""
        return tuple(f.name for f in dataclasses.fields(cls))

    def to_file(self) -> dict[str, Any]:
        """The state as the plain dict ``last.pt`` holds."""
        return {k: getattr(self, k) for k in self.keys()}

    def save(self, path: Path) -> None:
        """Write the state atomically (a crash leaves the previous ``last.pt``)."""
        atomic_save(self.to_file(), path)

    @classmethod
    def read(cls, path: Path) -> TrainingState:
        """The training state in ``path``, loaded as plain data (nothing in the file is run)."""
        st = load_plain(path, "training state")
        missing = [k for k in cls.keys() if not isinstance(st, dict) or k not in st]
        if missing:
            raise MpregError(
                f"{path} is not an mpreg training state (missing {', '.join(missing)}); "
                "delete it to start over or use another --out"
            )
        return cls(st["run_key"], int(st["iteration"]), st["model"], st["ema"],
                   int(st["ema_step"]), st["optimizer"], st["scheduler"], st["generator"],
                   list(st["history"]))  # fmt: skip
