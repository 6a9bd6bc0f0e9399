"""A fake Feetech motors bus for LeRobot's own `SO101Follower` (LeRobot ships no mock bus).

Assign it to `robot.bus` after constructing the follower; it implements what
`SOFollower.connect(calibrate=False)`, `configure()`, `get_observation()`, `send_action()` and
`disconnect()` call on a `FeetechMotorsBus`, in normalized follower units (arm [-100, 100],
gripper [0, 100]). Each `Goal_Position` write is recorded with the present position it was
applied to; the present position then moves a fraction `gain` toward the goal (a first-order
servo), so the next read sees motion.

Fault injection, counted in `Present_Position` sync_reads (1-based):
- `fail_read_after=N`: every read after the N-th raises ConnectionError (a lost bus);
- `interrupt_on_read=N`: the N-th read raises KeyboardInterrupt (Ctrl-C in the middle of a tick);
- `fail_write_after=N`: every Goal_Position write after the N-th raises ConnectionError.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

from lerobot.utils.errors import DeviceNotConnectedError

ARM_MOTORS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll")


@dataclass(frozen=True)
class GoalWrite:
    goal: dict[str, float]
    present: dict[str, float]  # the present position when the goal arrived
    torque: bool


class FakeFeetechBus:
    def __init__(self, motors: dict, start: dict[str, float] | None = None, gain: float = 0.5,
                 fail_read_after: int | None = None, interrupt_on_read: int | None = None,
                 fail_write_after: int | None = None):
        self.motors = dict(motors)
        self.present = {m: 0.0 for m in self.motors}
        if "gripper" in self.present:
            self.present["gripper"] = 50.0
        self.present.update(start or {})
        self.gain = gain
        self.fail_read_after, self.interrupt_on_read, self.fail_write_after = fail_read_after, interrupt_on_read, fail_write_after
        self.calibration: dict = {}
        self.connected = False
        self.torque = {m: False for m in self.motors}
        self.reads = 0
        self.goals: list[GoalWrite] = []
        self.register_writes: list[tuple[str, str, object]] = []
        self.calls: list[str] = []  # connect / configure_motors / disconnect(...) in order

    # ------------------------------------------------------------------ connection
    @property
    def is_connected(self) -> bool:
        return self.connected

    @property
    def is_calibrated(self) -> bool:
        return True

    def connect(self, handshake: bool = True) -> None:
        self.calls.append("connect")
        self.connected = True

    def disconnect(self, disable_torque: bool = True) -> None:
        if not self.connected:
            raise DeviceNotConnectedError("FakeFeetechBus is not connected.")
        self.calls.append(f"disconnect(disable_torque={disable_torque})")
        if disable_torque:
            self.disable_torque()
        self.connected = False

    # ------------------------------------------------------------------ torque / config
    def _names(self, motors) -> list[str]:
        if motors is None:
            return list(self.motors)
        return [motors] if isinstance(motors, str) else list(motors)

    def enable_torque(self, motors=None, num_retry: int = 0) -> None:
        for m in self._names(motors):
            self.torque[m] = True

    def disable_torque(self, motors=None, num_retry: int = 0) -> None:
        for m in self._names(motors):
            self.torque[m] = False

    @contextmanager
    def torque_disabled(self, motors=None):
        self.disable_torque(motors)
        try:
            yield
        finally:
            self.enable_torque(motors)

    def configure_motors(self, return_delay_time: int = 0, maximum_acceleration: int = 254, acceleration: int = 254) -> None:
        self.calls.append("configure_motors")

    def read_calibration(self) -> dict:
        return dict(self.calibration)

    def write_calibration(self, calibration_dict: dict, cache: bool = True) -> None:
        self.calibration = dict(calibration_dict)

    # ------------------------------------------------------------------ registers
    def _check(self) -> None:
        if not self.connected:
            raise DeviceNotConnectedError("FakeFeetechBus is not connected.")

    def read(self, data_name: str, motor: str, *, normalize: bool = True, num_retry: int = 0):
        self._check()
        return self.sync_read(data_name, motor)[motor] if data_name == "Present_Position" else 0

    def write(self, data_name: str, motor: str, value, *, normalize: bool = True, num_retry: int = 0) -> None:
        self._check()
        self.register_writes.append((data_name, motor, value))

    def sync_read(self, data_name: str, motors=None, *, normalize: bool = True, num_retry: int = 0) -> dict[str, float]:
        self._check()
        if data_name != "Present_Position":
            return {m: 0 for m in self._names(motors)}
        self.reads += 1
        if self.interrupt_on_read is not None and self.reads == self.interrupt_on_read:
            raise KeyboardInterrupt
        if self.fail_read_after is not None and self.reads > self.fail_read_after:
            raise ConnectionError(f"Failed to sync read 'Present_Position' on ids={list(range(1, 7))} after "
                                  f"{num_retry + 1} tries. [TxRxResult] There is no status packet!")
        return {m: float(self.present[m]) for m in self._names(motors)}

    def sync_write(self, data_name: str, values, *, normalize: bool = True, num_retry: int = 0) -> None:
        self._check()
        if data_name != "Goal_Position":
            self.register_writes.append((data_name, "*", values))
            return
        if self.fail_write_after is not None and len(self.goals) >= self.fail_write_after:
            raise ConnectionError("Failed to sync write 'Goal_Position' [TxRxResult] Port is in use!")
        if not isinstance(values, dict):
            values = {m: values for m in self.motors}
        goal = {m: float(v) for m, v in values.items()}
        self.goals.append(GoalWrite(goal, dict(self.present), all(self.torque.values())))
        for m, g in goal.items():
            if self.torque[m]:
                self.present[m] += self.gain * (g - self.present[m])
