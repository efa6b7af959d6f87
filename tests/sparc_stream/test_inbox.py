"""The byte-bounded hand-over queue, and the robot's actions inbox built on it."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from sim_client.link import RobotLink
from sparc_stream import keys, session, wire
from sparc_stream.inbox import ByteInbox, approx_bytes
from sparc_stream.session import MessagePublisher, ZenohConfig
from sparc_stream.telemetry import Metrics
from sparc_stream.types import ACTION_DIM


def test_newest_is_refused_once_the_bytes_are_spent():
    box = ByteInbox(100)
    assert [box.put(i, 30) for i in range(4)] == [0, 0, 0, 1]
    assert box.nbytes() == 90 and box.put("big", 101) == 1
    assert [box.get(0) for _ in range(4)] == [0, 1, 2, None]
    assert box.empty() and box.nbytes() == 0


def test_oldest_is_evicted_to_make_room():
    box = ByteInbox(100, drop="oldest")
    assert [box.put(i, 40) for i in range(3)] == [0, 0, 1]
    assert box.put("x", 80) == 2
    assert box.get_all() == ["x"] and box.nbytes() == 0


def test_get_waits_for_a_put():
    box = ByteInbox(10)
    threading.Timer(0.05, lambda: box.put("late", 1)).start()
    assert box.get(timeout=5.0) == "late"


def test_bad_bounds_are_refused():
    with pytest.raises(ValueError, match="max_bytes"):
        ByteInbox(0)
    with pytest.raises(ValueError, match="drop"):
        ByteInbox(10, drop="random")


def test_approx_bytes_counts_what_a_message_holds():
    a = wire.Actions(robot="r", obs_seq=1, actions=np.zeros((16, ACTION_DIM), np.float32),
                     timings={"policy_ms": 1.0}, server_id="s")
    assert 16 * ACTION_DIM * 4 < approx_bytes(a) < 16 * ACTION_DIM * 4 + 100


def test_the_robots_actions_inbox_holds_a_bounded_number_of_bytes():
    cfg = ZenohConfig(mode="peer", listen=(session.loopback(),), gossip_scouting=False,
                      scouting_delay_ms=0)
    metrics = Metrics("sim")
    chunk = np.zeros((1024, ACTION_DIM), np.float32)  # 28 KB, the largest chunk allowed
    with session.open_session(cfg) as zs:
        link = RobotLink(zs, "robot0", ("agentview",), 64, metrics, use_shm=False,
                         inbox_bytes=100_000)
        try:
            with MessagePublisher(zs, keys.actions("robot0")) as pub:
                for seq in range(50):  # 1.4 MB sent, nobody reading
                    pub.put(wire.Actions(robot="robot0", obs_seq=seq, actions=chunk,
                                         timings={}, server_id="s"))
                end = time.monotonic() + 10
                while metrics.counter("received.actions") < 50 and time.monotonic() < end:
                    time.sleep(0.01)
            got = link.answers()
        finally:
            link.close()
    assert metrics.counter("received.actions") == 50
    assert len(got) == 3 and metrics.counter("dropped.inbox.actions") == 47
    assert [a.msg.obs_seq for a in got] == [47, 48, 49]  # the newest chunks stay
