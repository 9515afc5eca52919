"""A FAKE of the AUBO SDK's RPC objects, for tests only (we have no AUBO controller).

``FakeAuboRpcClient`` has the method names :mod:`mpreg.runner.aubo` calls on
``pyaubo_sdk.RpcClient`` and the objects it hands out (robot interface, state, motion
control, algorithm, I/O, math). It is not a simulator of the arm: it holds a TCP pose that
jumps (or moves a fraction ``tracking`` of the way) to each ``servoCartesian`` target, returns
a configurable wrench, records every call in ``calls`` as ``(name, args)``, and can be told to
be unreachable (``connect`` raises) or to use another RPY convention (to test the check).
Nothing in it is evidence of how the real controller behaves.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from mpreg.runner.aubo import matrix_to_quat_wxyz, rpy_to_matrix

DEFAULT_POSE = (0.42, 0.0, 0.22, 3.141592653589793, 0.0, 0.0)  # tool z down, as the sim's home


class FakeAuboRpcClient:
    """Fake ``pyaubo_sdk.RpcClient`` (see the module docstring). Test double only."""

    def __init__(
        self,
        pose: Sequence[float] = DEFAULT_POSE,
        wrench: Sequence[float] | Callable[[FakeAuboRpcClient], Sequence[float]] = (
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        ),
        unreachable: bool = False,
        login_ok: bool = True,
        rpy_convention: str = "zyx",
        tracking: float = 1.0,
        robot_names: Sequence[str] = ("rob1",),
    ) -> None:
        self.pose = [float(v) for v in pose]
        self.joints = [0.0, -0.45, 1.9, 0.0, 1.5708, 0.0]
        self.wrench = wrench
        self.unreachable = unreachable
        self.login_ok = login_ok
        self.rpy_convention = rpy_convention
        self.tracking = float(tracking)
        self.robot_names = list(robot_names)
        self.calls: list[tuple[str, tuple[Any, ...]]] = []
        self.connected = False
        self.logged_in = False
        self.servo_mode = False
        self.speed_fraction: float | None = None
        self.servo_targets: list[list[float]] = []
        self.tool_outputs: dict[int, bool] = {}
        self.stopped = 0
        self._robot = _FakeRobotInterface(self)

    def _log(self, name: str, *args: Any) -> None:
        self.calls.append((name, args))

    def names(self) -> list[str]:
        """Names of the calls made so far, in order."""
        return [c[0] for c in self.calls]

    def current_wrench(self) -> list[float]:
        w = self.wrench(self) if callable(self.wrench) else self.wrench
        return [float(v) for v in w]

    # ---------------------------------------------------------------- RpcClient API
    def setRequestTimeout(self, ms: int) -> int:  # noqa: N802 - SDK naming
        self._log("setRequestTimeout", ms)
        return 0

    def connect(self, host: str, port: int) -> int:
        self._log("connect", host, port)
        if self.unreachable:
            raise ConnectionRefusedError(f"connection to {host}:{port} refused (fake)")
        self.connected = True
        return 0

    def hasConnected(self) -> bool:  # noqa: N802
        return self.connected

    def login(self, user: str, password: str) -> int:
        self._log("login", user, password)
        self.logged_in = self.connected and self.login_ok
        return 0 if self.logged_in else -1

    def hasLogined(self) -> bool:  # noqa: N802
        return self.logged_in

    def logout(self) -> int:
        self._log("logout")
        self.logged_in = False
        return 0

    def disconnect(self) -> int:
        self._log("disconnect")
        self.connected = False
        return 0

    def getRobotNames(self) -> list[str]:  # noqa: N802
        self._log("getRobotNames")
        return list(self.robot_names)

    def getRobotInterface(self, name: str) -> _FakeRobotInterface:  # noqa: N802
        self._log("getRobotInterface", name)
        if name not in self.robot_names:
            raise KeyError(name)
        return self._robot

    def getMath(self) -> _FakeMath:  # noqa: N802
        return _FakeMath(self)


class _FakeMath:
    def __init__(self, c: FakeAuboRpcClient) -> None:
        self.c = c

    def rpyToQuaternion(self, rpy: Sequence[float]) -> list[float]:  # noqa: N802
        self.c._log("rpyToQuaternion", list(rpy))
        if self.c.rpy_convention == "zyx":
            r = rpy_to_matrix(rpy)
        else:  # R = Rx @ Ry @ Rz: another Euler order, for the mismatch test
            r = rpy_to_matrix([-float(v) for v in rpy]).T
        return [float(v) for v in matrix_to_quat_wxyz(r)]


class _FakeRobotInterface:
    def __init__(self, c: FakeAuboRpcClient) -> None:
        self.c = c
        self._state = _FakeRobotState(c)
        self._motion = _FakeMotionControl(c)
        self._algo = _FakeRobotAlgorithm(c)
        self._io = _FakeIoControl(c)

    def getRobotState(self) -> _FakeRobotState:  # noqa: N802
        return self._state

    def getMotionControl(self) -> _FakeMotionControl:  # noqa: N802
        return self._motion

    def getRobotAlgorithm(self) -> _FakeRobotAlgorithm:  # noqa: N802
        return self._algo

    def getIoControl(self) -> _FakeIoControl:  # noqa: N802
        return self._io


class _FakeRobotState:
    def __init__(self, c: FakeAuboRpcClient) -> None:
        self.c = c

    def getTcpPose(self) -> list[float]:  # noqa: N802
        return list(self.c.pose)

    def getJointPositions(self) -> list[float]:  # noqa: N802
        return list(self.c.joints)

    def getTcpForceSensors(self) -> list[float]:  # noqa: N802
        return self.c.current_wrench()

    def getTcpForce(self) -> list[float]:  # noqa: N802
        return self.c.current_wrench()


class _FakeRobotAlgorithm:
    def __init__(self, c: FakeAuboRpcClient) -> None:
        self.c = c

    def forwardKinematics(self, q: Sequence[float]) -> tuple[list[float], int]:  # noqa: N802
        """Fake FK: the current TCP pose for the current joints (no kinematic model)."""
        self.c._log("forwardKinematics", list(q))
        return list(self.c.pose), 0


class _FakeMotionControl:
    def __init__(self, c: FakeAuboRpcClient) -> None:
        self.c = c

    def setSpeedFraction(self, f: float) -> int:  # noqa: N802
        self.c._log("setSpeedFraction", f)
        self.c.speed_fraction = float(f)
        return 0

    def setServoMode(self, on: bool) -> int:  # noqa: N802
        self.c._log("setServoMode", on)
        self.c.servo_mode = bool(on)
        return 0

    def isServoModeEnabled(self) -> bool:  # noqa: N802
        return self.c.servo_mode

    def servoCartesian(
        self,
        pose: Sequence[float],
        a: float,
        v: float,
        t: float,  # noqa: N802
        lookahead_time: float,
        gain: float,
    ) -> int:
        self.c._log("servoCartesian", list(pose), a, v, t, lookahead_time, gain)
        if not self.c.servo_mode:
            return -1
        target = [float(x) for x in pose]
        self.c.servo_targets.append(target)
        cur = np.asarray(self.c.pose)
        k = self.c.tracking
        pos = cur[:3] + k * (np.asarray(target[:3]) - cur[:3])
        rpy = target[3:] if k >= 1.0 else list(cur[3:])
        self.c.pose = [float(x) for x in pos] + [float(x) for x in rpy]
        return 0

    def stopLine(self, acc: float, acc_rot: float) -> int:  # noqa: N802
        self.c._log("stopLine", acc, acc_rot)
        self.c.stopped += 1
        return 0

    def stopJoint(self, acc: float) -> int:  # noqa: N802
        self.c._log("stopJoint", acc)
        self.c.stopped += 1
        return 0


class _FakeIoControl:
    def __init__(self, c: FakeAuboRpcClient) -> None:
        self.c = c

    def setToolDigitalOutput(self, index: int, value: bool) -> int:  # noqa: N802
        self.c._log("setToolDigitalOutput", index, value)
        self.c.tool_outputs[int(index)] = bool(value)
        return 0
