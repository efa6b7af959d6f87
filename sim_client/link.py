"""The robot's side of the wire: observations out, action chunks in.

Per observation the robot publishes one :class:`~sparc_stream.wire.RawFrame` per
camera on ``sparc/<robot>/raw/<camera>`` (shared memory on one host), then one
:class:`~sparc_stream.wire.Obs` with the same ``seq`` on ``sparc/<robot>/obs``;
the edge encodes the frames and the server answers with
:class:`~sparc_stream.wire.Actions` (``obs_seq = seq``) on ``sparc/<robot>/actions``,
or, when it gave up on that observation, with an
:class:`~sparc_stream.wire.ObsDropped` on the same key; both come out of
:meth:`RobotLink.answers` in arrival order.

Sequence numbers grow over the whole life of the process, across episodes, so
a late answer to an earlier episode's observation can never be taken for an
answer to this one. They start from the wall clock in microseconds: a sim that
restarts against a running edge and server then keeps counting upwards, and
the other ends never mistake its new observations for old ones.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from sparc_stream import keys, session, wire
from sparc_stream.inbox import ByteInbox, approx_bytes
from sparc_stream.session import MessagePublisher
from sparc_stream.telemetry import Metrics

log = logging.getLogger(__name__)


class StartupTimeout(RuntimeError):
    """The edge or server did not come up within the startup timeout."""


@dataclass(frozen=True)
class Answer:
    """An action chunk, or a drop notice, and when it arrived (``perf_counter`` seconds)."""

    msg: wire.Actions | wire.ObsDropped
    received: float


@dataclass(frozen=True)
class Sent:
    """What one published observation cost and when it left."""

    seq: int
    published: float  # perf_counter just before the obs message went out
    publish_ms: float  # packing + putting the raw frames and the obs
    raw_bytes: int  # the raw frames, packed (same host: shared memory)
    obs_bytes: int  # the obs message, packed (goes to the edge and across to the server)


class RobotLink:
    """Publishers for raw frames, observations and telemetry; a subscriber for actions."""

    def __init__(self, zsession, robot: str, cameras: Iterable[str], frame_bytes: int,
                 metrics: Metrics, use_shm: bool = True, inbox_bytes: int = 4 * 2**20) -> None:
        self.robot = robot
        self.cameras = tuple(cameras)
        self._session = zsession
        self._metrics = metrics
        # Bounded in bytes, whatever a peer sends; the oldest chunk is the one to lose.
        self._inbox = ByteInbox(inbox_bytes, drop="oldest")
        self._seq_lock = threading.Lock()
        self._next_seq = time.time_ns() // 1000
        self._raw = {c: session.raw_publisher(zsession, robot, c, metrics, frame_bytes,
                                              use_shm=use_shm) for c in self.cameras}
        self._obs = MessagePublisher(zsession, keys.obs(robot), metrics)
        self._telemetry = MessagePublisher(zsession, keys.telemetry(robot), metrics)
        self._sub = session.subscribe(zsession, keys.actions(robot), self._on_actions, metrics)
        self._token = session.declare_alive(zsession, robot, "sim")

    # ------------------------------------------------------------ outgoing

    def new_seq(self) -> int:
        with self._seq_lock:
            seq = self._next_seq
            self._next_seq += 1
            return seq

    def publish(self, images: dict[str, np.ndarray], state: np.ndarray, task: str,
                instruction: str, capture_ns: int,
                committed: np.ndarray | None = None) -> Sent:
        """Raw frames first, then the obs that completes them (the edge waits for both).
        ``committed``: the queued actions the robot executes before the answer arrives."""
        t0 = time.perf_counter()
        seq = self.new_seq()
        h, w = next(iter(images.values())).shape[:2]
        raw_bytes = 0
        for cam in self.cameras:
            raw_bytes += self._raw[cam].put(wire.RawFrame(
                robot=self.robot, camera=cam, seq=seq, capture_ns=capture_ns, image=images[cam]))
        # The answer can arrive (on Zenoh's thread) before put() returns: time the send from
        # just before the obs that completes the observation goes out.
        published = time.perf_counter()
        obs_bytes = self._obs.put(wire.Obs(
            seq=seq, capture_ns=capture_ns, robot=self.robot, task=task, instruction=instruction,
            state=np.asarray(state, np.float32), cameras=self.cameras, height=h, width=w,
            **({"committed": np.asarray(committed, np.float32)}
               if committed is not None and len(committed) else {})))
        return Sent(seq, published, (time.perf_counter() - t0) * 1e3, raw_bytes, obs_bytes)

    def publish_telemetry(self) -> None:
        self._telemetry.put(self._metrics.snapshot())

    # ------------------------------------------------------------ incoming

    def _on_actions(self, msg: wire.Message, key: keys.Key) -> None:
        # Zenoh's thread: only hand over; the control loop decides what the chunk is worth.
        dropped = self._inbox.put(Answer(msg, time.perf_counter()), approx_bytes(msg))
        if dropped:
            self._metrics.drop("inbox.actions", dropped)

    def answers(self) -> list[Answer]:
        """Every chunk and drop notice received since the last call, oldest first (never
        blocks)."""
        return self._inbox.get_all()

    def wait_answer(self, timeout: float) -> Answer | None:
        return self._inbox.get(timeout)

    # ------------------------------------------------------------ peers

    def missing_roles(self, roles: Iterable[str]) -> list[str]:
        alive = {k.camera for k in session.alive_now(self._session,
                                                       keys.all_liveliness(self.robot), 0.5)}
        return [r for r in roles if r not in alive]

    def wait_for_roles(self, roles: tuple[str, ...], timeout: float,
                       stop: threading.Event) -> bool:
        """Block until every role's liveliness token is up; False if ``stop`` was set first."""
        if not roles:
            return True
        deadline = time.monotonic() + timeout
        missing = list(roles)
        while not stop.is_set():
            # A token can arrive before the subscriptions of the same peer: wait for both, or
            # the first observation goes nowhere and realtime waits out obs_timeout_s for it.
            missing = self.missing_roles(roles) or self._unmatched()
            if not missing:
                log.info("peers up: %s", ", ".join(roles))
                return True
            if time.monotonic() > deadline:
                raise StartupTimeout(
                    f"no {' or '.join(missing)} for robot {self.robot!r} after {timeout:.0f} s "
                    f"(liveliness {keys.all_liveliness(self.robot)}); check --connect/--listen")
            stop.wait(0.25)
        return False

    def _unmatched(self) -> list[str]:
        pubs = [*self._raw.values(), self._obs]
        return [f"a subscriber on {p.key}" for p in pubs if not p.matching()]

    def close(self) -> None:
        self._token.undeclare()
        self._sub.undeclare()
        for pub in (*self._raw.values(), self._obs, self._telemetry):
            pub.close()
