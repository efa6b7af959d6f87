"""Restarts and partitions mid-stream (issue 10, item 7): the stream goes on after each.

Robot, edge, relay and server are real Zenoh sessions on loopback and the daemons
run their ``main``; the robot publishes at 20 Hz whether answered or not, as a
realtime robot does, while the test restarts the edge, cuts the relay's link for
a few seconds, or closes the relay (the network path between the two sides: the
demo's daemons peer directly, so the relay stands in for it) and opens a new one.
A deployment routes through a Zenoh router (``sparc router``, docs/DEPLOY.md): with
robot, edge and server as its clients, the router is closed and a new one started.
After each: no daemon exits with an error, every observation from the recovery on
is answered, the recovery is measured in observations, and every image the policy
got is the encoder's own reconstruction (never a decode against the wrong state).
The ``slow`` variant SIGKILLs an edge running as ``sparc edge``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from relay_rig import RelayedStream, truth
from stream_fixtures import (
    CAMERAS,
    Endpoints,
    RecordingPolicy,
    frame_of,
    one_torch_thread,  # noqa: F401  (a fixture)
    state_of,
    tiny_policy,
    wait_for,
)

from sparc_stream import session
from sparc_stream.session import ZenohConfig

PERIOD_S = 0.05  # 20 Hz, the control rate
LOOP = 20  # the synthetic scene repeats its motion every LOOP steps
BEFORE = 25  # observations streamed before the disruption (ends mid-LOOP: no scene cut)
AFTER_S = 2.5  # seconds streamed after the disruption ended
RECOVER_WITHIN = 30  # observations from the end of a disruption to the first answer again
WARM_UP = 3  # observations a restarted daemon may give up on while it warms up


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def image_of(cam: str, seq: int) -> np.ndarray:
    return frame_of(cam, seq % LOOP)


def state_at(seq: int) -> np.ndarray:
    return state_of(seq % LOOP)


class Streamer:
    """Publishes observations at PERIOD_S on a thread until stopped; ``sent[seq]`` is when."""

    def __init__(self, robot) -> None:
        self.robot, self.sent = robot, {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="test-streamer")
        self._thread.start()

    def _run(self) -> None:
        seq, due = 0, time.perf_counter()
        while not self._stop.is_set():
            self.sent[seq] = time.perf_counter()
            self.robot.publish(seq, seq % LOOP)
            seq, due = seq + 1, due + PERIOD_S
            self._stop.wait(max(0.0, due - time.perf_counter()))

    def wait_sent(self, n: int) -> None:
        assert wait_for(lambda: len(self.sent) >= n, timeout=n * PERIOD_S * 10)

    def stop(self) -> range:
        self._stop.set()
        self._thread.join(10)
        return range(len(self.sent))


def disrupted(rs: RelayedStream, policy: RecordingPolicy, disrupt) -> dict:
    """Stream, ``disrupt(rs)`` after BEFORE observations, stream AFTER_S more; check the
    decodes and the recovery, return the figures."""
    streamer = Streamer(rs.robot)
    streamer.wait_sent(BEFORE)
    # An edge in a process of its own drops its first frames for a second or more on the
    # loaded 2-core host while its encoders open: wait for the stream to be answered, then
    # go on to the same point of the scene's loop.
    assert wait_for(lambda: len(rs.robot.answered()) >= BEFORE // 2, timeout=10), (
        rs.robot.counters("edge"), rs.robot.counters("server"))
    sent = len(streamer.sent)
    streamer.wait_sent(sent + (BEFORE - sent) % LOOP)
    began = time.perf_counter()
    disrupt(rs)
    ended = time.perf_counter()
    time.sleep(AFTER_S)
    seqs = streamer.stop()
    wait_for(lambda: seqs[-1] in rs.robot.answered(), timeout=3.0)
    answered = set(rs.robot.answered())
    first_after = min(s for s in seqs if streamer.sent[s] >= ended)
    resumed = min((s for s in answered if s >= first_after), default=None)
    assert resumed is not None, (sorted(answered), rs.robot.counters("server"))
    unanswered_after = [s for s in seqs[resumed:-1] if s not in answered]
    # the service before the disruption, once it was up: the share the server gave up on
    up = min(answered)
    before = [s for s in seqs if up <= s and streamer.sent[s] < began]
    lost_before = sum(s not in answered for s in before) / max(1, len(before))
    figures = {"observations": len(seqs), "answered": len(answered),
               "down_s": round(ended - began, 2), "recovery_obs": resumed - first_after,
               "stalled_obs": len(seqs) - len(answered),
               "told_dropped": len(rs.robot.told_dropped()),
               "lost_before": round(lost_before, 2)}
    print(f"\n{figures}, unanswered after recovery {unanswered_after}")
    # Once the stream is back every observation is answered as before the disruption, or
    # given up by the server with a notice; none is lost without a word. A host that cannot
    # serve this 20 Hz stream gives up on some observations before the disruption too (40
    # to 58 % of them in the hyperprior rig on one 2-core host, every one with a notice), so
    # the bar is the service before it: at most 10 points more given up after recovery,
    # and WARM_UP more: a new edge's first encodes run slower than its steady ones (7
    # given up against 5 allowed once on a slow host, all in the first second).
    told = rs.robot.told_dropped()
    assert all(s in told for s in unanswered_after), (unanswered_after, figures)
    allowed = WARM_UP + int((len(seqs) - resumed) * (lost_before + 0.1))
    assert len(unanswered_after) <= allowed, (unanswered_after, figures)
    assert figures["recovery_obs"] <= RECOVER_WITHIN, figures
    return figures


def check_decodes(rs: RelayedStream, policy: RecordingPolicy, tap_may_miss=False) -> None:
    """Every image the policy got is the encoder's own reconstruction of that frame; with
    ``tap_may_miss`` (a tap behind a router), those the tap could not follow are left out,
    and they are few."""
    expected = truth(rs.codec, rs.tap, image_of, state_at, tap_may_miss)
    seen = policy.by_seq()
    assert seen
    unknown = []
    for seq, observation in seen.items():
        np.testing.assert_array_equal(observation.state, state_at(seq))
        for cam in CAMERAS:
            if (seq, cam) not in expected and tap_may_miss:
                unknown.append((seq, cam))
                continue
            assert np.array_equal(observation.images[cam], expected[(seq, cam)]), (seq, cam)
    assert len(unknown) <= 0.1 * len(seen) * len(CAMERAS), (unknown, len(seen))


@pytest.mark.parametrize("codec", ["hyperprior", "h264"])
def test_a_restarted_edge_resumes_the_stream(codec):
    policy = RecordingPolicy(tiny_policy())
    with RelayedStream(codec, policy=policy) as rs:
        disrupted(rs, policy, RelayedStream.restart_edge)
    assert rs.rcs == [0, 0, 0], rs.rcs  # the first edge, the server, the second edge
    for cam in CAMERAS:  # the new edge's streams start again at frame 0, a refresh frame
        restarts = [f for f in rs.tap.frames[cam][1:] if f.seq == 0]
        assert len(restarts) == 1 and restarts[0].refresh, cam
    check_decodes(rs, policy)


def test_a_cut_link_resumes_after_it_heals():
    policy = RecordingPolicy(tiny_policy())

    def cut(rs: RelayedStream) -> None:
        rs.relay.partition(True)
        time.sleep(3.0)
        rs.relay.partition(False)

    with RelayedStream("h264", policy=policy) as rs:
        disrupted(rs, policy, cut)
    assert rs.rcs == [0, 0], rs.rcs
    assert rs.relay_counters.get("up.partitioned.frame", 0) >= 40, rs.relay_counters
    check_decodes(rs, policy)


def test_a_restarted_relay_resumes_the_stream():
    policy = RecordingPolicy(tiny_policy())
    with RelayedStream("h264", policy=policy) as rs:
        disrupted(rs, policy, lambda r: r.restart_relay(down_s=2.0))
        edge = rs.robot.counters("edge")
    assert rs.rcs == [0, 0], rs.rcs
    # The edge saw the server go with the path and come back, and refreshed its streams.
    assert edge.get("server_lost", 0) >= 1 and edge.get("server_joined", 0) >= 2, edge
    check_decodes(rs, policy)


class KilledEdge:
    """``sparc edge`` in a process of its own; ``close()`` SIGKILLs it (no goodbye: its
    liveliness token goes with its session) and returns 0 once it is gone."""

    def __init__(self, cfg) -> None:
        argv = [sys.executable, "-m", "sparc_stream.cli", "edge", "--robot", cfg.robot,
                "--cameras", *cfg.cameras, "--codec", cfg.codec,
                "--image-height", str(cfg.image_height), "--image-width", str(cfg.image_width),
                "--telemetry-period-s", str(cfg.telemetry_period_s), "--mode", "peer",
                "--listen", *cfg.zenoh.listen, "--connect", *cfg.zenoh.connect,
                "--no-multicast-scouting", "--no-gossip-scouting", "--scouting-delay-ms", "0"]
        self.proc = subprocess.Popen(argv, env={**os.environ, "PYTHONUNBUFFERED": "1"})

    def close(self) -> int:
        if self.proc.poll() is not None:
            return self.proc.returncode  # it died by itself: an error
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)
        return 0


class ProcessEdgeStream(RelayedStream):
    def start_edge(self):
        return KilledEdge(self.ep.edge_config(self.codec))


@pytest.mark.slow
def test_a_killed_edge_process_is_replaced():
    policy = RecordingPolicy(tiny_policy())
    with ProcessEdgeStream("h264", policy=policy) as rs:
        disrupted(rs, policy, RelayedStream.restart_edge)
    assert rs.rcs == [0, 0, 0], rs.rcs
    check_decodes(rs, policy)


class RoutedEndpoints(Endpoints):
    """Robot, edge and server as clients of one router; ``relay()`` is that router."""

    def __init__(self) -> None:
        super().__init__()
        self.router = session.loopback()

    def _client(self) -> ZenohConfig:
        return ZenohConfig(mode="client", connect=(self.router,), multicast_scouting=False)

    def robot_config(self) -> ZenohConfig:
        return self._client()

    def edge_config(self, codec: str = "jpeg", **kw):
        cfg = super().edge_config(codec, **kw)
        cfg.zenoh = self._client()
        return cfg

    def server_config(self, codec: str = "jpeg", **kw):
        cfg = super().server_config(codec, **kw)
        cfg.zenoh = self._client()
        return cfg

    def relay(self, faults=None, directions=()) -> Router:
        return Router(self.router)


class Router:
    """A Zenoh router session (what ``sparc router`` runs) for the block's lifetime."""

    def __init__(self, endpoint: str) -> None:
        self.cfg = ZenohConfig(mode="router", listen=(endpoint,), multicast_scouting=False)

    def __enter__(self) -> Router:
        self._zs = session.open_session(self.cfg)
        return self

    def __exit__(self, *exc) -> None:
        self._zs.close()

    def counters(self) -> dict[str, int]:
        return {}


def test_a_restarted_router_resumes_the_stream():
    policy = RecordingPolicy(tiny_policy())
    with RelayedStream("h264", policy=policy, endpoints=RoutedEndpoints()) as rs:
        disrupted(rs, policy, lambda r: r.restart_relay(down_s=2.0))
        edge = rs.robot.counters("edge")
    assert rs.rcs == [0, 0], rs.rcs
    assert edge.get("server_joined", 0) >= 2, edge  # the server's token came back with it
    # The robot's tap is a client of the router too: it misses what the router was
    # forwarding as it closed, which the server may have got.
    check_decodes(rs, policy, tap_may_miss=True)
