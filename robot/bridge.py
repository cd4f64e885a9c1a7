"""The robot bridge protocol: line-delimited JSON over TCP, and the console's client driver.

A real robot's controller implements the server side (``microneuro virtual-robot`` is one,
over the plant simulator). Every message is one JSON object on one line:

robot -> console
    {"type": "hello", "version": 1, "q_min": [8], "q_max": [8], "qdot_max": [8], "rate_hz": f}
    {"type": "state", "t": f, "q": [8], "setpoint": [8]}         at the device rate
console -> robot
    {"type": "setpoint", "q": [8]}                                actuator setpoint [m]
    {"type": "stop"}                                              hold the measured position
    {"type": "heartbeat", "t": f}                                 at least every 100 ms
    {"type": "aux", "illumination": f, "irrigation": b, "suction": b}

The robot holds when it hears nothing from the console for 200 ms; the console treats a robot
that sends no state for 100 ms (200 ms if its bytes wait unread: the console was late), sends
something that does not parse, reports a state outside its own limits (checked on arrival), or
floods the link (more than 4x its rate for 1 s; the excess is read late, never faster) as a
fault (ESTOP).
"""

from __future__ import annotations

import select
import socket
import threading
import time
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from robot.driver import ActuatorLimits, AuxState, DriverHealth, RobotState
from robot.params import format_validation_error

PROTOCOL_VERSION = 1
Vec8 = Annotated[
    list[Annotated[float, Field(allow_inf_nan=False)]], Field(min_length=8, max_length=8)
]
STATE_TIMEOUT_S = 0.1
CONSOLE_TIMEOUT_S = 0.2
HEARTBEAT_S = 0.05
LIMIT_SLACK = 0.02  # a reported q may exceed the robot's limits by this fraction of its range
STATE_RATE_MARGIN = 4.0  # state lines read per second: at most this times the hello's rate_hz
MIN_STATES_PER_S = 200.0  # ... and never fewer than this
FLOOD_FAULT_S = 1.0  # a robot over that budget for this long is a fault


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Hello(_M):
    type: Literal["hello"]
    version: Literal[1]
    q_min: Vec8
    q_max: Vec8
    qdot_max: Vec8
    rate_hz: Annotated[float, Field(gt=0, le=10_000, allow_inf_nan=False)]


class State(_M):
    type: Literal["state"]
    t: Annotated[float, Field(allow_inf_nan=False)]
    q: Vec8
    setpoint: Vec8


class Setpoint(_M):
    type: Literal["setpoint"]
    q: Vec8


class Stop(_M):
    type: Literal["stop"]


class Aux(_M):
    type: Literal["aux"]
    illumination: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]
    irrigation: bool
    suction: bool


class Heartbeat(_M):
    type: Literal["heartbeat"]
    t: Annotated[float, Field(allow_inf_nan=False)] = 0.0


RobotMessage = Annotated[Hello | State, Field(discriminator="type")]
ConsoleMessage = Annotated[Setpoint | Stop | Heartbeat | Aux, Field(discriminator="type")]
_ROBOT = TypeAdapter(RobotMessage)
_CONSOLE = TypeAdapter(ConsoleMessage)
MAX_LINE = 64 * 1024


class BridgeError(RuntimeError):
    pass


def encode(msg: BaseModel) -> bytes:
    return (msg.model_dump_json() + "\n").encode()


def decode(line: bytes, side: Literal["robot", "console"]) -> BaseModel:
    """Parse one line from the robot or from the console; ``BridgeError`` names the problem."""
    if len(line) > MAX_LINE:
        raise BridgeError(f"line of {len(line)} bytes is too long")
    try:
        return (_ROBOT if side == "robot" else _CONSOLE).validate_json(line)
    except ValidationError as err:
        raise BridgeError(format_validation_error(err, "(message)", "unknown field")) from None


@dataclass
class FloodBudget:
    """At most ``per_s`` state lines a second are read: in a window that reaches its share the
    reader sleeps the window out (TCP back-pressure slows the robot, not the console's loop,
    which shares the interpreter); windows over budget for ``FLOOD_FAULT_S`` are a fault."""

    per_s: float
    window_s: float = 0.1
    start: float = float("-inf")
    count: int = 0
    over_since: float | None = None
    excess: int = 0  # lines read late because of the budget (the robot sent too many)

    def pace(self, now: float) -> str | None:
        if now - self.start >= self.window_s:
            if self.count < self.per_s * self.window_s:
                self.over_since = None
            self.start, self.count = now, 0
        self.count += 1
        if self.count <= self.per_s * self.window_s:
            return None
        self.excess += 1
        self.over_since = now if self.over_since is None else self.over_since
        time.sleep(max(0.0, self.start + self.window_s - now))
        if now - self.over_since > FLOOD_FAULT_S:
            return f"robot floods the link (over {self.per_s:.0f} states/s for {FLOOD_FAULT_S} s)"
        return None


class TcpRobotDriver:
    """A ``RobotDriver`` for a robot behind the bridge protocol (``tcp://HOST:PORT``)."""

    def __init__(
        self,
        host: str,
        port: int,
        connect_timeout_s: float = 3.0,
        state_timeout_s: float = STATE_TIMEOUT_S,
    ) -> None:
        self.state_timeout_s = state_timeout_s
        try:
            self._sock = socket.create_connection((host, port), timeout=connect_timeout_s)
        except OSError as err:
            raise BridgeError(f"robot bridge tcp://{host}:{port}: cannot connect ({err})") from None
        self._sock.settimeout(connect_timeout_s)
        self._file = self._sock.makefile("rb")
        try:
            hello = decode(self._file.readline(MAX_LINE + 1), "robot")
        except (OSError, BridgeError) as err:
            self._sock.close()
            raise BridgeError(f"robot bridge: no valid hello ({err})") from None
        if not isinstance(hello, Hello):
            self._sock.close()
            raise BridgeError("robot bridge: the first message must be hello")
        self._limits = ActuatorLimits(
            np.array(hello.q_min), np.array(hello.q_max), np.array(hello.qdot_max)
        )
        self._rate_hz = hello.rate_hz
        self._lock = threading.Lock()
        self._state: RobotState | None = None
        self._last_rx = time.monotonic()
        self._fault = ""
        self._setpoint: np.ndarray | None = None
        self._stop_flag = threading.Event()
        self._send_lock = threading.Lock()
        self._sock.settimeout(None)
        self._reader = threading.Thread(target=self._read, name="bridge-rx", daemon=True)
        self._writer = threading.Thread(target=self._heartbeat, name="bridge-tx", daemon=True)
        self._reader.start()
        self._writer.start()

    @property
    def limits(self) -> ActuatorLimits:
        return self._limits

    def _read(self) -> None:
        budget = FloodBudget(max(MIN_STATES_PER_S, STATE_RATE_MARGIN * self._rate_hz))
        while not self._stop_flag.is_set():
            flooding = budget.pace(time.monotonic())  # sleeps out a window over its budget
            if flooding is not None:
                self._set_fault(flooding)
            try:
                line = self._file.readline(MAX_LINE + 1)
            except OSError as err:
                self._set_fault(f"bridge connection failed: {err}")
                return
            if not line:
                self._set_fault("bridge closed the connection")
                return
            try:
                msg = decode(line, "robot")
            except BridgeError as err:
                self._set_fault(f"bridge sent nonsense: {err}")
                continue
            if isinstance(msg, State):
                q, setpoint = np.array(msg.q), np.array(msg.setpoint)
                wrong = self._outside_limits(q, "q") or self._outside_limits(setpoint, "setpoint")
                if wrong:  # checked on arrival: a fault within the next cycle
                    self._set_fault(f"robot state out of its limits: {wrong}")
                    continue
                with self._lock:
                    self._state = RobotState(msg.t, q, setpoint)
                    self._last_rx = time.monotonic()

    def _outside_limits(self, q: np.ndarray, name: str) -> str:
        """'' if q is within the robot's own limits (a little slack: sensor noise)."""
        lim = self._limits
        slack = LIMIT_SLACK * (lim.q_max - lim.q_min)
        bad = np.flatnonzero((q < lim.q_min - slack) | (q > lim.q_max + slack))
        if not len(bad):
            return ""
        i = int(bad[0])
        return f"{name}[{i}] = {q[i]:.3g} (limits {lim.q_min[i]:.3g} .. {lim.q_max[i]:.3g})"

    def _set_fault(self, text: str) -> None:
        with self._lock:
            if not self._fault:
                self._fault = text

    def _send(self, msg: BaseModel) -> None:
        try:
            with self._send_lock:
                self._sock.sendall(encode(msg))
        except OSError as err:
            self._set_fault(f"bridge send failed: {err}")

    def _heartbeat(self) -> None:
        while not self._stop_flag.wait(HEARTBEAT_S):
            self._send(Heartbeat(type="heartbeat", t=time.monotonic()))

    def read_state(self) -> RobotState:
        with self._lock:
            if self._state is None:
                q = np.clip(np.zeros(8), self._limits.q_min, self._limits.q_max)
                return RobotState(0.0, q, q.copy())
            return self._state

    def command(self, q: np.ndarray) -> None:
        q = np.asarray(q, float)
        if q.shape != (8,) or not np.all(np.isfinite(q)):
            raise ValueError(f"setpoint must be 8 finite numbers, got {q!r}")
        q = np.clip(q, self._limits.q_min, self._limits.q_max)
        self._send(Setpoint(type="setpoint", q=q.tolist()))

    def stop(self) -> None:
        self._send(Stop(type="stop"))

    def set_aux(self, aux: AuxState) -> None:
        self._send(
            Aux(
                type="aux",
                illumination=aux.illumination,
                irrigation=aux.irrigation,
                suction=aux.suction,
            )
        )

    def health(self) -> DriverHealth:
        with self._lock:
            age = time.monotonic() - self._last_rx
            fault = self._fault
        if fault:
            return DriverHealth(False, fault, age)
        if age > self.state_timeout_s and not (age < 2 * self.state_timeout_s and self._unread()):
            return DriverHealth(False, f"bridge silent for {age * 1e3:.0f} ms", age)
        return DriverHealth(True, "", age)

    def _unread(self) -> bool:
        """Bytes wait on the socket that the reader has not read yet: the robot spoke, and it
        is this process that is late (stalled: a tick woke 50 ms late on an idle machine, the
        reader behind it), not the robot that is silent. This excuses a state up to twice the
        bound old, no longer: a reader that never catches up is a fault all the same."""
        try:
            return bool(select.select([self._sock], [], [], 0)[0])
        except (OSError, ValueError):  # closed meanwhile: the reader reports why
            return False

    def close(self) -> None:
        self._stop_flag.set()
        try:
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._sock.close()
