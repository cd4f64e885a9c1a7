"""The plant simulator behind the bridge protocol, as its own process: the real-robot path,
exercised end to end (``microneuro virtual-robot --port N``).

One console at a time. The plant advances in real time at ``rate_hz``; setpoints move it; a
console silent for 200 ms makes it hold; a line that does not parse is answered by nothing but
ignored (the robot keeps holding what it had).
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np

from robot.bridge import (
    CONSOLE_TIMEOUT_S,
    MAX_LINE,
    Aux,
    BridgeError,
    Hello,
    Setpoint,
    State,
    Stop,
    decode,
    encode,
)
from robot.driver import AuxState
from robot.meshes.clearance import Walls
from robot.params import RobotParams
from robot.plant import PlantConfig
from robot.simulated_driver import SimulatedRobot


class VirtualRobot:
    def __init__(
        self,
        params: RobotParams,
        config: PlantConfig,
        host: str = "127.0.0.1",
        port: int = 0,
        rate_hz: float = 100.0,
        q0: np.ndarray | None = None,
        walls: Walls | None = None,
    ) -> None:
        self.robot = SimulatedRobot(params, config, q0, walls)
        self.params = params
        self.rate_hz = rate_hz
        try:
            self._srv = socket.create_server((host, port))
        except OSError as err:
            why = f"cannot listen on {host}:{port} ({err.strerror}): choose another --port"
            raise OSError(why) from None
        self.port = self._srv.getsockname()[1]
        self._stop = threading.Event()
        self.silent = threading.Event()  # tests: stop sending state (a bridge gone silent)
        self.garbage = threading.Event()  # tests: send nonsense
        self._thread = threading.Thread(target=self._serve, name="virtual-robot", daemon=True)

    def start(self) -> VirtualRobot:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._srv.close()
        self._thread.join(timeout=2.0)

    def _serve(self) -> None:
        self._srv.settimeout(0.2)
        while not self._stop.is_set():
            try:
                conn, _ = self._srv.accept()
            except OSError:
                continue
            self._session(conn)

    def _session(self, conn: socket.socket) -> None:
        p = self.params
        conn.sendall(
            encode(
                Hello(
                    type="hello",
                    version=1,
                    q_min=p.q_min.tolist(),
                    q_max=p.q_max.tolist(),
                    qdot_max=p.qdot_max.tolist(),
                    rate_hz=self.rate_hz,
                )
            )
        )
        last_rx = [time.monotonic()]
        done = threading.Event()

        def reader() -> None:
            f = conn.makefile("rb")
            while not done.is_set():
                try:
                    line = f.readline(MAX_LINE + 1)
                except OSError:
                    break
                if not line:
                    break
                try:
                    msg = decode(line, "console")
                except BridgeError:
                    continue
                last_rx[0] = time.monotonic()
                if isinstance(msg, Setpoint):
                    self.robot.command(np.array(msg.q))
                elif isinstance(msg, Stop):
                    self.robot.stop()
                elif isinstance(msg, Aux):
                    self.robot.set_aux(AuxState(msg.illumination, msg.irrigation, msg.suction))
            done.set()

        threading.Thread(target=reader, daemon=True).start()
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        try:
            while not done.is_set() and not self._stop.is_set():
                if time.monotonic() - last_rx[0] > CONSOLE_TIMEOUT_S:
                    self.robot.stop()  # the console went quiet: hold
                st = self.robot.advance(period)
                if self.garbage.is_set():
                    conn.sendall(b'{"type": "state", "q": "not numbers"}\n')
                elif not self.silent.is_set():
                    s = self.robot.read_state()
                    conn.sendall(
                        encode(
                            State(
                                type="state", t=st.t, q=s.q.tolist(), setpoint=s.setpoint.tolist()
                            )
                        )
                    )
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))
        except OSError:
            pass
        finally:
            done.set()
            conn.close()
