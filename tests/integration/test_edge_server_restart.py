"""The server goes away mid-stream and a new one starts: the stream resumes.

The codec is H.264 (stateful: a new decoder cannot read the running stream's
P-frames until a key frame), so resuming needs a refresh requested and served.
The default test stops the first server through its stop event; the ``slow``
one runs ``sparc server`` in a subprocess and SIGKILLs it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest
from stream_fixtures import (
    CAMERAS,
    Daemon,
    Endpoints,
    RecordingPolicy,
    Robot,
    edge_heard_server,
    local,
    one_torch_thread,  # noqa: F401  (a fixture)
    tiny_policy,
    wait_for,
)

from edge.daemon import main as edge_main
from server.daemon import main as server_main
from sparc_stream import session

CODEC = "h264"
RESUME_WITHIN = 4  # observations after the new server is up


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def resumed_at(robot: Robot, first: int, limit: int) -> int | None:
    """Step from seq ``first`` until an observation is answered; return that seq."""
    for seq in range(first, first + limit):
        if robot.step(seq, timeout=2.0) is not None:
            return seq
    return None


def publish_unanswered(robot: Robot, seqs: range) -> None:
    """Observations while no server is up; the edge encodes and sends them anyway. One at a
    time, as a robot would: a burst overflows the edge's job queue, which drops the oldest
    frame by design."""
    for seq in seqs:
        robot.publish(seq)
        assert wait_for(lambda n=seq + 1: all(
            robot.counters("edge").get(f"encoded.{c}", 0) >= n for c in CAMERAS)), \
            sorted(robot.counters("edge").items())


def check_edge_saw_the_gap(robot: Robot, down_steps: int) -> None:
    """The edge's telemetry shows the server lost and back, and refreshes served."""
    def counters_show_it() -> bool:
        c = robot.counters("edge")
        return (c.get("server_lost", 0) >= 1 and c.get("server_joined", 0) >= 2
                and all(c.get(f"refresh_served.{cam}", 0) >= 1 for cam in CAMERAS)
                and all(c.get(f"sent_without_server.{cam}", 0) >= down_steps for cam in CAMERAS))
    assert wait_for(counters_show_it), sorted(robot.counters("edge").items())


def test_a_restarted_server_resumes_the_stream():
    ep = Endpoints()
    with session.open_session(local(listen=(ep.robot,))) as zs:
        robot = Robot(zs)
        edge = Daemon(edge_main, ep.edge_config(CODEC))
        server = Daemon(server_main, ep.server_config(CODEC), policy=tiny_policy())
        try:
            assert wait_for(lambda: robot.alive("edge") and robot.alive("server"))
            # The robot seeing the server's token does not mean the edge has its route yet.
            assert wait_for(lambda: edge_heard_server(robot, times=1))
            assert all(robot.step(seq) is not None for seq in range(3))
            assert server.close() == 0
            assert wait_for(lambda: not robot.alive("server"))
            publish_unanswered(robot, range(3, 6))
            second = RecordingPolicy(tiny_policy())
            server = Daemon(server_main, ep.server_config(CODEC), policy=second)
            assert wait_for(lambda: robot.alive("server"))
            assert wait_for(lambda: edge_heard_server(robot, times=2))
            seq = resumed_at(robot, 6, RESUME_WITHIN)
            assert seq is not None, robot.counters("server")
            # From there on every observation is answered again.
            assert all(robot.step(s) is not None for s in range(seq + 1, seq + 3))
            check_edge_saw_the_gap(robot, down_steps=3)
            assert 3 not in robot.answered() and 5 not in robot.answered()
            assert edge.thread.is_alive()
        finally:
            server.close()
            assert edge.close() == 0
            robot.close()


@pytest.mark.slow
def test_a_killed_server_process_is_replaced(tmp_path):
    from server.policy.checkpoint import save_policy

    weights = save_policy(tiny_policy(), tmp_path / "tiny.safetensors")
    ep = Endpoints()
    cfg = ep.server_config(CODEC)
    argv = [sys.executable, "-m", "sparc_stream.cli", "server", "--robot", cfg.robot,
            "--cameras", *cfg.cameras, "--codec", CODEC, "--policy-path", str(weights),
            "--refresh-interval-s", "0.05", "--telemetry-period-s", "0.2",
            "--mode", "peer", "--connect", *cfg.zenoh.connect, "--no-multicast-scouting",
            "--no-gossip-scouting", "--scouting-delay-ms", "0"]
    with session.open_session(local(listen=(ep.robot,))) as zs:
        robot = Robot(zs)
        edge = Daemon(edge_main, ep.edge_config(CODEC))
        proc = subprocess.Popen(argv, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        server = None
        try:
            assert wait_for(lambda: robot.alive("edge") and robot.alive("server"), timeout=60)
            assert wait_for(lambda: edge_heard_server(robot, times=1))
            assert all(robot.step(seq) is not None for seq in range(3))
            proc.send_signal(signal.SIGKILL)  # no goodbye: its token goes with its session
            proc.wait(timeout=10)
            assert wait_for(lambda: not robot.alive("server"), timeout=30)
            publish_unanswered(robot, range(3, 6))
            server = Daemon(server_main, cfg, policy=tiny_policy())
            assert wait_for(lambda: robot.alive("server"))
            assert wait_for(lambda: edge_heard_server(robot, times=2))
            seq = resumed_at(robot, 6, RESUME_WITHIN)
            assert seq is not None, robot.counters("server")
            check_edge_saw_the_gap(robot, down_steps=3)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            if server is not None:
                server.close()
            assert edge.close() == 0
            robot.close()
