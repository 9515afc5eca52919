"""Reading one TOML table of a protocol: typed getters whose errors name the key.

``protocol_parse`` reads every protocol table through :class:`_Table`
(``settings.full.weights.jerk: must be a number >= 0``); a key the reader did not ask for is
an error when the table is ``done()``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from mpreg.ledger.errors import MpregError


def _err(key: str, message: str) -> MpregError:
    """The error for ``key``, named as it is in the protocol file."""
    return MpregError(f"{key}: {message}")


class _Table:
    """A TOML table being read: typed getters, and every key not read is an error."""

    def __init__(self, data: Any, path: str) -> None:
        if not isinstance(data, Mapping):
            raise _err(path, "must be a table")
        self.data = dict(data)
        self.path = path
        self.seen: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = ..., required: bool = True) -> Any:
        self.seen.add(name)
        if name in self.data:
            return self.data[name]
        if default is not ...:
            return default
        raise _err(self.key(name), "missing")

    def table(self, name: str, required: bool = True) -> _Table:
        value = self.raw(name, default=... if required else {})
        return _Table(value, self.key(name))

    def str(self, name: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> str:
        v = self.raw(name, default)
        if not isinstance(v, str):
            raise _err(self.key(name), "must be a string")
        if choices is not None and v not in choices:
            raise _err(self.key(name), f"must be one of {', '.join(choices)}, got {v!r}")
        return v

    def text(self, name: str, default: Any = ...) -> str:
        v = self.str(name, default)
        if default is ... and not v.strip():
            raise _err(self.key(name), "must not be empty")
        return v

    def int(
        self, name: str, default: Any = ..., minimum: int | None = None,
        maximum: int | None = None,
    ) -> int:  # fmt: skip
        v = self.raw(name, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise _err(self.key(name), "must be an integer")
        if minimum is not None and v < minimum:
            raise _err(self.key(name), f"must be an integer >= {minimum}")
        if maximum is not None and v > maximum:
            raise _err(self.key(name), f"must be an integer <= {maximum}")
        return v

    def num(
        self,
        name: str,
        default: Any = ...,
        minimum: float | None = None,
        positive: bool = False,
        below: float | None = None,
    ) -> float:
        v = self.raw(name, default)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            what = "> 0" if positive else (f">= {minimum:g}" if minimum is not None else "")
            raise _err(self.key(name), f"must be a number{' ' + what if what else ''}")
        if positive and v <= 0:
            raise _err(self.key(name), "must be a number > 0")
        if minimum is not None and v < minimum:
            raise _err(self.key(name), f"must be a number >= {minimum:g}")
        if below is not None and v >= below:
            raise _err(self.key(name), f"must be a number < {below:g}")
        return float(v)

    def bool(self, name: str, default: Any = ...) -> bool:
        v = self.raw(name, default)
        if not isinstance(v, bool):
            raise _err(self.key(name), "must be true or false")
        return v

    def strs(self, name: str, default: Any = ..., choices: tuple[str, ...] | None = None):
        v = self.raw(name, default)
        if not isinstance(v, list | tuple) or not all(isinstance(x, str) for x in v):
            raise _err(self.key(name), "must be a list of strings")
        if choices is not None:
            for x in v:
                if x not in choices:
                    raise _err(self.key(name), f"{x!r} is not one of {', '.join(choices)}")
        if len(set(v)) != len(v):
            raise _err(self.key(name), "has duplicates")
        return tuple(v)

    def vec3(self, name: str) -> tuple[float, float, float]:
        v = self.raw(name)
        if (
            not isinstance(v, list)
            or len(v) != 3
            or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
            or not all(math.isfinite(x) for x in v)
        ):
            raise _err(self.key(name), "must be a list of 3 numbers (x, y, z in metres)")
        return tuple(float(x) for x in v)  # type: ignore[return-value]

    def done(self) -> None:
        extra = [k for k in self.data if k not in self.seen]
        if extra:
            raise _err(self.key(extra[0]), "unknown key")
