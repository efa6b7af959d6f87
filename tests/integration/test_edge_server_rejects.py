"""Bad messages on every topic a daemon subscribes to are rejected, logged and counted,
and the daemons go on serving: the edge takes raw, obs and control, the server obs
and frame.

Each test sends every kind of bad payload (malformed, truncated, oversized, another
protocol version, plus what only the daemon can tell: an unknown camera, a wrong
size or state) and then a good observation, which must still be answered.
"""

from __future__ import annotations

import dataclasses
import logging

import msgpack
import numpy as np
import pytest
from stream_fixtures import (
    CAMERAS,
    ROBOT,
    SIZE,
    Daemon,
    Endpoints,
    Robot,
    edge_heard_server,
    frame_of,
    local,
    one_torch_thread,  # noqa: F401  (a fixture)
    state_of,
    tiny_policy,
    wait_for,
)

from codec.registry import make_encoder
from edge.daemon import main as edge_main
from server.daemon import main as server_main
from sparc_stream import keys, session, wire

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def stack():
    """A robot session, an edge and a server (jpeg), shared by this module's tests."""
    ep = Endpoints()
    with session.open_session(local(listen=(ep.robot,))) as zs:
        robot = Robot(zs)
        edge = Daemon(edge_main, ep.edge_config("jpeg"))
        server = Daemon(server_main, ep.server_config("jpeg"), policy=tiny_policy())
        try:
            assert wait_for(lambda: robot.alive("edge") and robot.alive("server")
                            and edge_heard_server(robot))
            yield zs, robot
        finally:
            rcs = (server.close(), edge.close())
            robot.close()
    assert rcs == (0, 0)


_seq = iter(range(1000, 10**6))


def good(kind: str) -> wire.Message:
    cam = CAMERAS[0]
    if kind == "raw":
        return wire.RawFrame(robot=ROBOT, camera=cam, seq=1, capture_ns=1,
                             image=frame_of(cam, 0))
    if kind == "obs":
        return wire.Obs(seq=1, capture_ns=1, robot=ROBOT, task="lift", instruction="lift",
                        state=state_of(0), cameras=CAMERAS, height=SIZE, width=SIZE)
    if kind == "control":
        return wire.Control(robot=ROBOT, camera="", kind="refresh", reason="test",
                            last_good_seq=-1)
    frame = make_encoder("jpeg").encode(frame_of(cam, 0))
    return dataclasses.replace(frame, robot=ROBOT, camera=cam, obs_seq=1)


STRING_FIELD = {"raw": "camera", "obs": "instruction", "control": "reason", "frame": "codec"}


def wire_faults(kind: str) -> dict[str, bytes]:
    """Payloads the wire decoder refuses, by the reason it gives."""
    data = good(kind).to_bytes()
    body = msgpack.unpackb(data, raw=False, ext_hook=msgpack.ExtType)
    return {
        "malformed": b"\xc1 not msgpack",
        "truncated": data[: len(data) - 5],
        "oversized": msgpack.packb({**body, STRING_FIELD[kind]: "x" * (wire.MAX_STR + 1)},
                                   use_bin_type=True),
        "version": msgpack.packb({**body, "v": wire.PROTOCOL_VERSION + 1}, use_bin_type=True),
    }


def send(zs, key: str, payloads: dict[str, bytes]) -> None:
    with zs.declare_publisher(key) as pub:
        for data in payloads.values():
            pub.put(data)


def rejected(robot: Robot, role: str, topic: str, reasons) -> bool:
    c = robot.counters(role)
    return all(c.get(f"rejected.{topic}.{r}", 0) >= 1 for r in reasons)


def answered_after(robot: Robot) -> bool:
    seq = next(_seq)
    return robot.step(seq, timeout=5.0) is not None


def logged(caplog, key: str, reasons) -> bool:
    text = "\n".join(r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING)
    return all(f"rejected message on {key} ({r}," in text for r in reasons)


def test_bad_raw_frames_are_rejected_by_the_edge(stack, caplog):
    zs, robot = stack
    cam = CAMERAS[0]
    faults = wire_faults("raw")
    send(zs, keys.raw(ROBOT, cam), faults)
    small = wire.RawFrame(robot=ROBOT, camera=cam, seq=1, capture_ns=1,
                          image=np.zeros((SIZE // 2, SIZE, 3), np.uint8))
    send(zs, keys.raw(ROBOT, cam), {"size": small.to_bytes()})
    reasons = [*faults, "size"]
    assert wait_for(lambda: rejected(robot, "edge", "raw", reasons)), robot.counters("edge")
    assert logged(caplog, keys.raw(ROBOT, cam), reasons)
    assert answered_after(robot)


def test_bad_observations_are_rejected_by_edge_and_server(stack, caplog):
    zs, robot = stack
    faults = wire_faults("obs")
    base = good("obs")
    daemon_faults = {
        "camera": dataclasses.replace(base, cameras=(*CAMERAS, "sideview")),
        "state": dataclasses.replace(base, state=np.zeros(3, np.float32)),
    }
    send(zs, keys.obs(ROBOT), {**faults, **{k: v.to_bytes() for k, v in daemon_faults.items()}})
    reasons = [*faults, *daemon_faults]
    for role in ("edge", "server"):
        assert wait_for(lambda r=role: rejected(robot, r, "obs", reasons)), robot.counters(role)
    assert logged(caplog, keys.obs(ROBOT), reasons)
    assert answered_after(robot)


def test_bad_control_messages_are_rejected_by_the_edge(stack, caplog):
    zs, robot = stack
    faults = wire_faults("control")
    other_camera = wire.Control(robot=ROBOT, camera="sideview", kind="refresh", reason="x",
                                last_good_seq=-1)
    send(zs, keys.control(ROBOT), {**faults, "camera": other_camera.to_bytes()})
    reasons = [*faults, "camera"]
    assert wait_for(lambda: rejected(robot, "edge", "control", reasons)), robot.counters("edge")
    assert logged(caplog, keys.control(ROBOT), reasons)
    # A good refresh request is still served: the next frames are refresh frames. The
    # request and the next observation travel on different keys, so on a loaded machine
    # that observation's frames may be encoded before the request lands: keep stepping.
    before = robot.counters("edge")
    send(zs, keys.control(ROBOT), {"good": good("control").to_bytes()})

    def served() -> bool:
        assert answered_after(robot)
        return all(robot.counters("edge").get(f"refresh_served.{c}", 0)
                   > before.get(f"refresh_served.{c}", 0) for c in CAMERAS)

    assert wait_for(served), robot.counters("edge")


def test_bad_frames_are_rejected_by_the_server(stack, caplog):
    zs, robot = stack
    cam = CAMERAS[0]
    faults = wire_faults("frame")
    no_obs = dataclasses.replace(good("frame"), obs_seq=-1)
    send(zs, keys.frame(ROBOT, cam), {**faults, "field": no_obs.to_bytes()})
    unknown = dataclasses.replace(good("frame"), camera="sideview")
    send(zs, keys.frame(ROBOT, "sideview"), {"camera": unknown.to_bytes()})
    reasons = [*faults, "field"]
    assert wait_for(lambda: rejected(robot, "server", "frame", [*reasons, "camera"])), (
        robot.counters("server"))
    assert logged(caplog, keys.frame(ROBOT, cam), reasons)
    assert logged(caplog, keys.frame(ROBOT, "sideview"), ["camera"])
    assert answered_after(robot)

