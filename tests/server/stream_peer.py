"""A whole `sparc server` (``server.daemon.main``) on loopback, and the test as its robot + edge.

``with ServerUnderTest(cfg, policy) as peer`` runs the server in a thread on its own
Zenoh session, waits for its liveliness token, then lets the test publish
observations with their encoded frames (``peer.send``) and collect the action
chunks (``peer.answers``); leaving the block stops the server (``peer.code``).
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
from loopback import local

from server.daemon import main
from sparc_stream import keys, session, wire
from sparc_stream.daemon_config import ServerConfig
from sparc_stream.session import MessagePublisher
from sparc_stream.telemetry import Metrics


def server_config(**kw) -> ServerConfig:
    return ServerConfig(zenoh=local(listen=(session.loopback(),)), **kw)


class ServerUnderTest:
    def __init__(self, cfg: ServerConfig, policy=None) -> None:
        self.cfg, self.policy = cfg, policy
        self.answers: list[wire.Actions] = []
        self.code: int | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run)

    def _run(self) -> None:
        self.code = main(self.cfg, policy=self.policy, stop=self._stop)

    def __enter__(self) -> ServerUnderTest:
        self._thread.start()
        robot = self.cfg.robot
        self._zs = session.open_session(local(connect=self.cfg.zenoh.listen))
        deadline = time.monotonic() + 60
        while keys.Key(robot, "alive", "server") not in session.alive_now(
                self._zs, keys.all_liveliness(robot), timeout=0.5):
            if time.monotonic() > deadline or not self._thread.is_alive():
                self.__exit__(None, None, None)
                raise RuntimeError(f"the server did not come up (exit code {self.code})")
        self._sub = session.subscribe(self._zs, keys.actions(robot),
                                      self._on_actions, Metrics("test"))
        self._obs = MessagePublisher(self._zs, keys.obs(robot))
        self._frames = {c: MessagePublisher(self._zs, keys.frame(robot, c))
                        for c in self.cfg.cameras}
        return self

    def send(self, seq: int, frames: dict[str, wire.Frame], state: np.ndarray,
             timeout: float = 30.0) -> wire.Actions:
        """Publish observation ``seq`` and its frames; wait for the chunk that answers it."""
        first, now = next(iter(frames.values())), time.time_ns()
        self._obs.put(wire.Obs(seq=seq, capture_ns=now, robot=self.cfg.robot,
                               task="lift", instruction="pick up the red cube", state=state,
                               cameras=tuple(frames), height=first.height, width=first.width))
        for cam, frame in frames.items():
            # As the edge stamps them: the raw frame's capture time, the obs it belongs to.
            self._frames[cam].put(dataclasses.replace(frame, robot=self.cfg.robot, camera=cam,
                                                      obs_seq=seq, capture_ns=now))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = [a for a in self.answers if a.obs_seq == seq]
            if got:
                return got[0]
            time.sleep(0.002)
        raise TimeoutError(f"no answer to observation {seq} within {timeout} s")

    def _on_actions(self, msg, key) -> None:
        if isinstance(msg, wire.Actions):  # drop notices answer nothing
            self.answers.append(msg)

    def __exit__(self, *exc) -> None:
        if hasattr(self, "_sub"):
            self._sub.undeclare()
            for pub in (self._obs, *self._frames.values()):
                pub.close()
        if hasattr(self, "_zs"):
            self._zs.close()
        self._stop.set()
        self._thread.join(timeout=30)
