"""The robot bridge: the virtual robot over TCP on loopback, a silent and a babbling bridge."""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest
from helpers import wait_for

from app.console.factory import build_console
from robot import kinematics as K
from robot.bridge import BridgeError, Hello, State, TcpRobotDriver, decode, encode
from robot.params import RobotParams
from robot.plant import PlantConfig
from robot.virtual_robot import VirtualRobot
from servo.scenarios.schema import load_scenario


@pytest.fixture()
def virtual(params: RobotParams, plant_config: PlantConfig):
    vr = VirtualRobot(params, plant_config, port=0, rate_hz=100.0).start()
    yield vr
    vr.stop()


def test_protocol_messages_are_validated() -> None:
    assert decode(b'{"type": "stop"}\n', "console").type == "stop"
    for bad, named in [
        (b'{"type": "setpoint", "q": [1, 2]}', "setpoint.q"),
        (b'{"type": "state", "t": 0, "q": [0,0,0,0,0,0,0,0]}', "state.setpoint"),
        (b"nonsense", "Invalid JSON"),
    ]:
        with pytest.raises(BridgeError, match=named):
            decode(bad, "robot" if b"state" in bad or bad == b"nonsense" else "console")


def test_virtual_robot_over_tcp(virtual: VirtualRobot, params: RobotParams) -> None:
    drv = TcpRobotDriver("127.0.0.1", virtual.port)
    try:
        assert np.allclose(drv.limits.q_max, params.q_max)
        assert wait_for(lambda: drv.health().ok)
        target = K.actuators(np.array([0.005, 0.3, 1.0, 0.0, 0.0, 0.0]), params)
        drv.command(target)
        assert wait_for(lambda: np.abs(drv.read_state().q - target).max() < 5e-5, 5.0)
        with pytest.raises(ValueError):
            drv.command(np.full(8, np.nan))
    finally:
        drv.close()


def test_silent_bridge_is_a_fault(virtual: VirtualRobot) -> None:
    drv = TcpRobotDriver("127.0.0.1", virtual.port)
    try:
        assert wait_for(lambda: drv.health().ok)
        virtual.silent.set()
        assert wait_for(lambda: not drv.health().ok, 10.0)
        assert "silent" in drv.health().reason
    finally:
        drv.close()


def test_a_state_waiting_unread_is_the_console_late_not_the_robot_silent(
    params: RobotParams,
) -> None:
    """A controller stalled (an evicted page, a late wake) finds the robot's states waiting on
    the socket, unread: that is not a silent robot, up to twice the bound. Beyond it, or with
    nothing waiting, it is. The reader is stopped so that what is sent stays unread."""
    q = np.clip(np.zeros(8), params.q_min, params.q_max).tolist()
    hello = Hello(
        type="hello",
        version=1,
        q_min=params.q_min.tolist(),
        q_max=params.q_max.tolist(),
        qdot_max=params.qdot_max.tolist(),
        rate_hz=100.0,
    )
    accepted: list[socket.socket] = []

    def robot_side(server: socket.socket) -> None:  # the driver waits for the hello
        accepted.append(server.accept()[0])
        accepted[0].sendall(encode(hello))

    with socket.create_server(("127.0.0.1", 0)) as server:
        hello_sender = threading.Thread(target=robot_side, args=(server,))
        hello_sender.start()
        drv = TcpRobotDriver("127.0.0.1", server.getsockname()[1])
        hello_sender.join()
        robot = accepted[0]
        try:
            drv._stop_flag.set()  # the reader ends after the next line it reads
            robot.sendall(encode(State(type="state", t=0.0, q=q, setpoint=q)))
            drv._reader.join(5.0)
            assert not drv._reader.is_alive()
            bound = drv.state_timeout_s
            drv._last_rx -= 1.5 * bound
            assert not drv.health().ok  # nothing waits: silent
            robot.sendall(encode(State(type="state", t=0.01, q=q, setpoint=q)))
            assert wait_for(drv._unread)
            assert drv.health().ok  # 1.5 bounds old, a state waiting
            drv._last_rx -= 0.6 * bound
            assert "bridge silent" in drv.health().reason  # 2.1 bounds: silent all the same
        finally:
            robot.close()
            drv.close()


def test_nonsense_from_the_bridge_estops_the_console(virtual, params: RobotParams) -> None:
    console = build_console(
        params, load_scenario("static"), robot_url=f"tcp://127.0.0.1:{virtual.port}"
    )
    loop = console.loop
    try:
        assert wait_for(lambda: loop.driver.health().ok)
        loop.tick()
        assert loop.mode == "HOLD"
        virtual.garbage.set()
        assert wait_for(lambda: not loop.driver.health().ok, 10.0)
        loop.tick()
        assert loop.mode == "ESTOP"
        assert any("nonsense" in e["text"] for e in loop.snapshot().telemetry["events"])
    finally:
        loop.driver.close()


def test_unreachable_bridge() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens here once closed
    with pytest.raises(BridgeError, match="cannot connect"):
        TcpRobotDriver("127.0.0.1", port, connect_timeout_s=1.0)


def test_aux_functions_reach_the_robot(virtual: VirtualRobot) -> None:
    from robot.driver import AuxState

    drv = TcpRobotDriver("127.0.0.1", virtual.port)
    try:
        drv.set_aux(AuxState(0.4, True, False))
        assert wait_for(lambda: virtual.robot.aux == AuxState(0.4, True, False))
    finally:
        drv.close()
