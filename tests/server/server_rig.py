"""The server daemon on a loopback session of its own, with the test's publishers and inboxes.

Shared by the server daemon tests (``rig_factory`` is a fixture of tests/server/conftest.py).
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest
from loopback import local, wait_for  # noqa: F401  (re-exported)
from policy_fixtures import tiny_config

from codec.baselines.synthetic import synthetic_frame
from codec.streams import open_decoders
from server.daemon import ServerDaemon
from server.policy.flow import FlowPolicy
from sparc_stream import keys, session, wire
from sparc_stream.daemon_config import ServerConfig
from sparc_stream.runtime import Supervisor
from sparc_stream.session import MessagePublisher
from sparc_stream.telemetry import Metrics

ROBOT, SIZE = "robot0", 32
CAMS = ("agentview", "robot0_eye_in_hand")


def small_policy() -> FlowPolicy:
    import torch

    torch.manual_seed(0)
    return FlowPolicy(tiny_config(cameras=CAMS, n_layers=1, flow_steps=1, chunk_size=4)).eval()


class Inbox:
    def __init__(self) -> None:
        self.items: list = []
        self._lock = threading.Lock()

    def __call__(self, msg, key) -> None:
        with self._lock:
            self.items.append(msg)

    def all(self) -> list:
        with self._lock:
            return list(self.items)


class Rig:
    """A ServerDaemon on a session of its own, and the test's publishers and inboxes."""

    def __init__(self, codec: str, policy=None, wrap=None, **cfg_kw) -> None:
        cfg_kw.setdefault("refresh_interval_s", 0.2)
        self.cfg = ServerConfig(robot=ROBOT, cameras=CAMS, codec=codec, server_id="s1",
                                zenoh=local(listen=(session.loopback(),)), **cfg_kw)
        self.policy = policy or small_policy()
        self.zs = session.open_session(self.cfg.zenoh)
        self.metrics = Metrics("server")
        decoders = open_decoders(codec, CAMS, self.cfg.codec_options, self.cfg.codec_weights)
        if wrap is not None:
            decoders = {c: wrap(d) for c, d in decoders.items()}
        self.daemon = ServerDaemon(self.cfg, self.zs, decoders, self.policy, self.metrics)
        self.stop = threading.Event()
        self.supervisor = Supervisor(self.stop)
        self.controls, self.actions, self.dropped = Inbox(), Inbox(), Inbox()
        m = Metrics("test")
        self._subs = [session.subscribe(self.zs, keys.control(ROBOT), self.controls, m),
                      session.subscribe(self.zs, keys.actions(ROBOT), self._on_actions, m)]
        self.obs_pub = MessagePublisher(self.zs, keys.obs(ROBOT))
        self.frame_pubs = {c: MessagePublisher(self.zs, keys.frame(ROBOT, c)) for c in CAMS}
        self.daemon.start(self.supervisor)

    def obs(self, seq: int, committed: np.ndarray | None = None) -> None:
        extra = {} if committed is None else {"committed": committed}
        self.obs_pub.put(wire.Obs(seq=seq, capture_ns=time.time_ns(), robot=ROBOT, task="lift",
                                  instruction="pick up the red cube",
                                  state=np.zeros(9, np.float32), cameras=CAMS, height=SIZE,
                                  width=SIZE, **extra))

    def frame(self, cam: str, frame: wire.Frame, obs_seq: int, capture_ns: int = 0) -> None:
        """Publish ``frame`` as camera ``cam``'s frame of ``obs_seq``, captured now by default."""
        self.frame_pubs[cam].put(dataclasses.replace(
            frame, robot=ROBOT, camera=cam, obs_seq=obs_seq,
            capture_ns=capture_ns or time.time_ns()))

    def _on_actions(self, msg, key) -> None:
        (self.actions if isinstance(msg, wire.Actions) else self.dropped)(msg, key)

    def answered(self) -> list[int]:
        return [a.obs_seq for a in self.actions.all()]

    def told_dropped(self) -> dict[int, str]:
        """obs seq -> the reason of the server's drop notice for it."""
        return {d.obs_seq: d.reason for d in self.dropped.all()}

    def close(self) -> None:
        self.supervisor.join()
        assert self.supervisor.failed is None
        for s in self._subs:
            s.undeclare()
        self.daemon.close()
        self.zs.close()


@pytest.fixture
def rig_factory():
    rigs = []

    def make(*a, **kw) -> Rig:
        rigs.append(Rig(*a, **kw))
        return rigs[-1]

    yield make
    for r in rigs:
        r.close()


def image(t: int) -> np.ndarray:
    return synthetic_frame(SIZE, SIZE, t=t)
