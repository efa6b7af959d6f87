"""Frames + observations -> complete observations, by obs seq, in stream order.

Each camera's frames queue here in the order they arrived (a stream decoder
must see them in that order) and are handed out for decoding once their
observation, which carries the robot state the decoder needs, is known. An
observation is complete when every camera it names has a decoded image.

Frames are decoded even for observations that can no longer be served (an
older one, one whose other camera failed): a stream decoder's memory must see
every frame. Only the images are thrown away. When an observation completes,
every incomplete older one (a smaller seq; seqs only grow) is dropped: each
camera has decoded past it, so it can never complete. An older one that arrived
later (reordered on the way) does not take a newer one down with it. Not thread-safe: the server's
decode thread owns it.

A frame whose observation was lost on the way would block its camera's queue
until it expired (``max_age_s``, seconds: dozens of observations). So once a
later frame of the same camera, whose observation is known, has waited behind
it for ``LOST_OBS_AFTER_S``, the head frame is given up (``frame_obs_lost``); the
next frame then meets a stream gap and the server asks for a refresh at once.
The grace leaves room for an observation that is only reordered behind its frames.

A frame lost on the way leaves its observation open with nothing more to come (a
realtime robot sends no next observation until it hears back). So an open
observation whose frames have not all arrived ``overdue_s`` after it is given up
(``frames_overdue``) long before ``max_age_s``; the grace follows the server's own
pace (a multiple of the slowest recent completion), so a slow edge is not mistaken
for a lossy link. Until a first observation completed it is ``max_age_s``.

Every observation given up while it could still have been answered is also listed in
``gave_up`` as (obs seq, reason), a reason of ``wire.DROP_REASONS``, for the server to
tell the robot; the server drains the list.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np

from sparc_stream import wire

MAX_RECORDS = 256  # observations remembered at once (their state decodes late frames)
MAX_QUEUED = 32  # frames queued per camera, waiting for their observation
LOST_OBS_AFTER_S = 0.03  # a decodable frame waits this long behind one whose obs is lost
OVERDUE_FACTOR = 3.0  # frames overdue: this many times the slowest recent completion
PACE_WINDOW = 32  # completions the pace is taken over


@dataclass
class Arrival:
    """A frame as the server received it."""

    frame: wire.Frame
    received_ns: int  # wall clock
    received: float  # perf_counter seconds
    wire_bytes: int


@dataclass
class Record:
    obs: wire.Obs
    arrived: float  # perf_counter seconds
    images: dict[str, np.ndarray] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    first_frame: float | None = None  # perf_counter when its first frame arrived
    state: str = "open"  # open | done | dead


@dataclass(frozen=True)
class Complete:
    """An observation with every camera decoded, ready for the policy."""

    obs: wire.Obs
    images: dict[str, np.ndarray]
    timings: dict[str, float]
    first_frame: float  # perf_counter when its first frame arrived
    completed: float  # perf_counter


class Assembler:
    def __init__(self, cameras: tuple[str, ...], max_age_s: float,
                 frames_overdue_s: float | None = None) -> None:
        self.cameras = cameras
        self.max_age_s = max_age_s
        self.frames_overdue_s = max_age_s if frames_overdue_s is None else frames_overdue_s
        self._records: collections.OrderedDict[int, Record] = collections.OrderedDict()
        self._queues: dict[str, collections.deque[Arrival]] = {
            c: collections.deque() for c in cameras}
        self._pace: collections.deque[float] = collections.deque(maxlen=PACE_WINDOW)
        self.dropped: collections.Counter[str] = collections.Counter()
        self.gave_up: list[tuple[int, str]] = []  # (obs seq, wire.DROP_REASONS tag)

    def add_obs(self, obs: wire.Obs, now: float) -> None:
        old = self._records.pop(obs.seq, None)
        if old is not None and old.state == "open":
            self.dropped["obs_replaced"] += 1  # the same seq again: a restarted robot
        self._records[obs.seq] = Record(obs, now)
        while len(self._records) > MAX_RECORDS:
            seq, rec = self._records.popitem(last=False)
            if rec.state == "open":
                self.dropped["obs_evicted"] += 1
                self.gave_up.append((seq, "evicted"))

    def add_frame(self, camera: str, arrival: Arrival) -> None:
        queue = self._queues[camera]
        if len(queue) >= MAX_QUEUED:
            queue.popleft()
            self.dropped[f"frame_overflow.{camera}"] += 1
        queue.append(arrival)
        rec = self._records.get(arrival.frame.obs_seq)
        if rec is not None and rec.first_frame is None:
            rec.first_frame = arrival.received

    def next_decodable(self, now: float | None = None) -> tuple[str, Arrival, wire.Obs] | None:
        """The head frame of some camera whose observation is known, taken off its queue.

        With ``now``, head frames whose observation is lost are given up first.
        """
        if now is not None:
            self._give_up_lost(now)
        for cam, queue in self._queues.items():
            if queue and queue[0].frame.obs_seq in self._records:
                arrival = queue.popleft()
                rec = self._records[arrival.frame.obs_seq]
                if rec.first_frame is None:
                    rec.first_frame = arrival.received
                return cam, arrival, rec.obs
        return None

    def next_observation(self, now: float | None = None) -> list[tuple[str, Arrival, wire.Obs]]:
        """``next_decodable``'s frame and the head frames of the other cameras for the same
        observation, taken off their queues: one observation's frames, decoded as a batch."""
        first = self.next_decodable(now)
        if first is None:
            return []
        out = [first]
        seq = first[1].frame.obs_seq
        for cam, queue in self._queues.items():
            if cam != first[0] and queue and queue[0].frame.obs_seq == seq:
                arrival = queue.popleft()
                out.append((cam, arrival, first[2]))
        return out

    def blocked(self) -> bool:
        """Whether some camera's head frame waits for an observation while a later one could
        decode (the caller then polls ``next_decodable(now)`` more often)."""
        return any(self._blocked_since(q) is not None for q in self._queues.values())

    def _blocked_since(self, queue: collections.deque[Arrival]) -> float | None:
        if not queue or queue[0].frame.obs_seq in self._records:
            return None
        head = queue[0].frame.obs_seq
        return next((a.received for a in queue
                     if a.frame.obs_seq > head and a.frame.obs_seq in self._records), None)

    def _give_up_lost(self, now: float) -> None:
        for cam, queue in self._queues.items():
            while (since := self._blocked_since(queue)) is not None and (
                    now - since >= LOST_OBS_AFTER_S):
                lost = queue.popleft().frame.obs_seq
                self.dropped[f"frame_obs_lost.{cam}"] += 1
                self.gave_up.append((lost, "obs_lost"))

    def decoded(self, camera: str, obs_seq: int, image: np.ndarray,
                timings: dict[str, float], now: float) -> Complete | None:
        rec = self._records.get(obs_seq)
        if rec is None or rec.state != "open":
            self.dropped["frame_late"] += 1  # decoded for the stream's memory, image unused
            return None
        rec.images[camera] = image
        rec.timings.update(timings)
        if any(c not in rec.images for c in rec.obs.cameras):
            return None
        rec.state = "done"
        self._pace.append(now - rec.arrived)
        self._drop_older_than(obs_seq)
        return Complete(rec.obs, rec.images, rec.timings, rec.first_frame or rec.arrived, now)

    def failed(self, obs_seq: int, reason: str = "decode_failed") -> None:
        """A frame of this observation could not be decoded (or was refused, ``reason``):
        it will never complete."""
        self._give_up(obs_seq, "obs_decode_failed", reason)

    def overdue_s(self) -> float:
        """How long an open observation may wait for its frames before it is given up."""
        if not self._pace:
            return self.max_age_s
        return min(self.max_age_s, max(self.frames_overdue_s, OVERDUE_FACTOR * max(self._pace)))

    def expire(self, now: float) -> None:
        """Give up on observations whose frames are overdue, and on observations and queued
        frames older than ``max_age_s``."""
        deadline, overdue = now - self.max_age_s, now - self.overdue_s()
        for seq, rec in list(self._records.items()):
            if rec.state == "open" and rec.arrived < deadline:
                self._give_up(seq, "obs_timeout", "timeout")
            elif rec.state == "open" and rec.arrived < overdue:
                self._give_up(seq, "obs_frames_overdue", "frames_overdue")
        # Records keep their state twice as long, for frames that are late but still decode.
        while self._records and next(iter(self._records.values())).arrived < deadline - (
                self.max_age_s):
            self._records.popitem(last=False)
        for cam, queue in self._queues.items():
            while queue and queue[0].received < deadline and (
                    queue[0].frame.obs_seq not in self._records):
                lost = queue.popleft().frame.obs_seq
                self.dropped[f"frame_without_obs.{cam}"] += 1
                self.gave_up.append((lost, "obs_lost"))

    def queued(self) -> int:
        return sum(len(q) for q in self._queues.values())

    def _drop_older_than(self, obs_seq: int) -> None:
        for seq, rec in list(self._records.items()):  # in arrival order, which reordering upsets
            if seq < obs_seq and rec.state == "open":
                self._give_up(seq, "obs_incomplete", "incomplete")

    def _give_up(self, obs_seq: int, counter: str, reason: str) -> None:
        rec = self._records.get(obs_seq)
        if rec is not None and rec.state == "open":
            rec.state = "dead"
            rec.images.clear()
            self.dropped[counter] += 1
            self.gave_up.append((obs_seq, reason))
