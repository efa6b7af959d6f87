"""Shared pieces of the edge/server tests: loopback Zenoh sessions, a scripted robot,
a tiny fixed-seed policy, and daemons run in threads through their ``main(cfg)``.

Topology (explicit endpoints, multicast and gossip scouting off): the robot
listens, the edge listens and connects to the robot, a server connects to both,
so a restarted server needs no one to reconnect to it.
"""

from __future__ import annotations

import statistics
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
import torch
from loopback import local, wait_for  # noqa: F401  (re-exported)

from codec.baselines.synthetic import synthetic_frame
from server.policy.flow import FlowPolicy, FlowPolicyConfig
from server.policy.tokenizer import build_vocab
from sparc_stream import keys, session, wire
from sparc_stream.daemon_config import EdgeConfig, ServerConfig
from sparc_stream.telemetry import Metrics
from sparc_stream.types import STATE_DIM

ROBOT = "robot0"
CAMERAS = ("agentview", "robot0_eye_in_hand")
SIZE = 64
INSTRUCTION = "lift the red cube"


def edge_heard_server(robot: Robot, times: int = 1) -> bool:
    """The edge's own telemetry says it has seen the server's token ``times`` times: the
    robot seeing that token does not mean the edge already has its route to the server."""
    return robot.counters("edge").get("server_joined", 0) >= times


def tiny_policy(cameras: tuple[str, ...] = CAMERAS) -> FlowPolicy:
    torch.manual_seed(0)
    cfg = FlowPolicyConfig(cameras=cameras, image_size=SIZE, input_size=16, chunk_size=8,
                           d_model=32, n_layers=1, n_heads=4, cnn_channels=(8, 16),
                           cnn_strides=(2, 2), pool=2, flow_steps=2,
                           vocab=build_vocab([INSTRUCTION]))
    return FlowPolicy(cfg).eval()


class RecordingPolicy:
    """The tiny policy, remembering every observation the server handed it."""

    def __init__(self, inner: FlowPolicy) -> None:
        self.inner = inner
        self.cameras = inner.cameras
        self.model_id = inner.model_id
        self.seen: list = []
        self._lock = threading.Lock()

    def infer(self, observation):
        with self._lock:
            self.seen.append(observation)
        return self.inner.infer(observation)

    def by_seq(self) -> dict:
        with self._lock:
            return {o.seq: o for o in self.seen}


class Endpoints:
    def __init__(self) -> None:
        self.robot = session.loopback()
        self.edge = session.loopback()

    def edge_config(self, codec: str = "jpeg", **kw) -> EdgeConfig:
        return EdgeConfig(robot=ROBOT, cameras=CAMERAS, image_height=SIZE, image_width=SIZE,
                          codec=codec, telemetry_period_s=0.2,
                          zenoh=local(listen=(self.edge,), connect=(self.robot,)), **kw)

    def server_config(self, codec: str = "jpeg", **kw) -> ServerConfig:
        kw.setdefault("refresh_interval_s", 0.05)
        return ServerConfig(robot=ROBOT, cameras=CAMERAS, codec=codec, telemetry_period_s=0.2,
                            server_id="test-server",
                            zenoh=local(connect=(self.robot, self.edge)), **kw)


class Daemon:
    """``main(cfg, stop=...)`` of a daemon on a thread; ``close()`` stops it and returns its rc."""

    def __init__(self, main: Callable[..., int], cfg, **kw) -> None:
        self.stop = threading.Event()
        self.rc: int | None = None

        def target() -> None:
            self.rc = main(cfg, stop=self.stop, **kw)

        self.thread = threading.Thread(target=target, name=f"test-{type(cfg).__name__}")
        self.thread.start()

    def close(self, timeout: float = 15.0) -> int | None:
        self.stop.set()
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "daemon did not stop"
        return self.rc


def frame_of(cam: str, step: int) -> np.ndarray:
    return synthetic_frame(SIZE, SIZE, t=step, seed=CAMERAS.index(cam))


def state_of(step: int) -> np.ndarray:
    return np.linspace(-1, 1, STATE_DIM, dtype=np.float32) * (1 + 0.1 * step)


class Robot:
    """Publishes RawFrame per camera then Obs (the sim's order); collects Actions and telemetry."""

    def __init__(self, zs) -> None:
        self.zs = zs
        self.metrics = Metrics("robot")
        nbytes = SIZE * SIZE * 3
        self._raw = {c: session.raw_publisher(zs, ROBOT, c, self.metrics, nbytes)
                     for c in CAMERAS}
        self._obs = session.MessagePublisher(zs, keys.obs(ROBOT), self.metrics)
        self.actions: dict[int, wire.Actions] = {}
        self.dropped: dict[int, wire.ObsDropped] = {}  # the server's drop notices
        self.telemetry: dict[str, wire.Telemetry] = {}
        self._published: dict[int, int] = {}  # seq -> time.monotonic_ns() at publish
        self._latency_s: dict[int, float] = {}  # seq -> seconds from publish to its answer
        self._lock = threading.Lock()
        self._subs = [session.subscribe(zs, keys.actions(ROBOT), self._on_actions, self.metrics),
                      session.subscribe(zs, keys.telemetry(ROBOT), self._on_telemetry,
                                        self.metrics)]

    def _on_actions(self, msg, key) -> None:
        now = time.monotonic_ns()
        with self._lock:
            (self.actions if isinstance(msg, wire.Actions) else self.dropped)[msg.obs_seq] = msg
            if isinstance(msg, wire.Actions) and msg.obs_seq in self._published:
                self._latency_s[msg.obs_seq] = (now - self._published[msg.obs_seq]) / 1e9

    def _on_telemetry(self, msg, key) -> None:
        with self._lock:
            self.telemetry[msg.source.split(":")[0]] = msg

    def publish(self, seq: int, step: int | None = None) -> None:
        step = seq if step is None else step
        now = time.time_ns()
        with self._lock:
            self._published[seq] = time.monotonic_ns()
        for cam in CAMERAS:
            self._raw[cam].put(wire.RawFrame(robot=ROBOT, camera=cam, seq=seq, capture_ns=now,
                                             image=frame_of(cam, step)))
        self._obs.put(wire.Obs(seq=seq, capture_ns=now, robot=ROBOT, task="lift",
                               instruction=INSTRUCTION, state=state_of(step), cameras=CAMERAS,
                               height=SIZE, width=SIZE))

    def step(self, seq: int, timeout: float = 10.0) -> wire.Actions | None:
        """Publish obs ``seq`` and wait for its answer (lockstep)."""
        self.publish(seq)
        wait_for(lambda: seq in self.answered(), timeout)
        return self.answered().get(seq)

    def answered(self) -> dict[int, wire.Actions]:
        with self._lock:
            return dict(self.actions)

    def median_latency_s(self) -> float:
        """Median seconds from publishing an observation to its answer, over those answered."""
        with self._lock:
            values = list(self._latency_s.values())
        assert values, "no observation was answered"
        return statistics.median(values)

    def told_dropped(self) -> dict[int, wire.ObsDropped]:
        with self._lock:
            return dict(self.dropped)

    def counters(self, role: str) -> dict[str, int]:
        with self._lock:
            t = self.telemetry.get(role)
        return dict(t.counters) if t is not None else {}

    def alive(self, role: str) -> bool:
        return keys.Key(ROBOT, "alive", role) in session.alive_now(
            self.zs, keys.all_liveliness(ROBOT), timeout=0.5)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        for p in (*self._raw.values(), self._obs):
            p.close()


@pytest.fixture
def one_torch_thread():
    """Torch on one thread for the test (the daemons' coders share this process)."""
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)
