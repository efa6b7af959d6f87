"""Pairs each raw camera frame with the observation of the same seq.

The robot publishes its raw frames and then the :class:`~sparc_stream.wire.Obs`
that names them, on different keys: either may arrive first. A camera frame
can be encoded only with its observation's robot state (SPARC's mask selector
is conditioned on it), so each half waits here for the other, at most
``max_pending_s``; a half that never finds its partner is dropped and counted.
Not thread-safe: the edge calls it under its own lock.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np

from sparc_stream import wire

MAX_PENDING = 64  # observations (and raw frames per camera) held at once, at most


@dataclass(frozen=True)
class Job:
    """One camera frame to encode with the state of its observation."""

    camera: str
    image: np.ndarray  # HxWx3 uint8
    capture_ns: int  # when the camera took the frame (wall clock, ns)
    received_ns: int  # when the frame reached the edge (wall clock, ns)
    received: float  # perf_counter seconds when the frame reached the edge
    obs: wire.Obs


class Pairer:
    def __init__(self, max_pending_s: float) -> None:
        self.max_pending_s = max_pending_s
        # seq -> (obs, arrival, cameras still waiting for their frame)
        self._obs: collections.OrderedDict[int, tuple[wire.Obs, float, set[str]]] = (
            collections.OrderedDict())
        # (seq, camera) -> (raw frame, arrival, arrival wall clock ns)
        self._raw: collections.OrderedDict[tuple[int, str], tuple[wire.RawFrame, float, int]] = (
            collections.OrderedDict())
        self.dropped: collections.Counter[str] = collections.Counter()

    def add_obs(self, obs: wire.Obs, now: float) -> list[Job]:
        waiting = set(obs.cameras)
        jobs = []
        for cam in obs.cameras:
            got = self._raw.pop((obs.seq, cam), None)
            if got is not None:
                jobs.append(_job(*got, obs))
                waiting.discard(cam)
        if waiting:
            if obs.seq in self._obs:
                self.dropped["obs_replaced"] += 1  # the same seq again: a restarted robot
            self._obs[obs.seq] = (obs, now, waiting)
            self._bound(self._obs, "obs_overflow")
        return jobs

    def add_raw(self, raw: wire.RawFrame, now: float, now_ns: int) -> Job | None:
        entry = self._obs.get(raw.seq)
        if entry is not None and raw.camera in entry[2]:
            obs, _, waiting = entry
            waiting.discard(raw.camera)
            if not waiting:
                del self._obs[raw.seq]
            return _job(raw, now, now_ns, obs)
        key = (raw.seq, raw.camera)
        if key in self._raw:
            self.dropped["raw_replaced"] += 1
        self._raw[key] = (raw, now, now_ns)
        self._bound(self._raw, "raw_overflow")
        return None

    def expire(self, now: float) -> None:
        """Drop the halves that waited longer than ``max_pending_s`` for their partner."""
        deadline = now - self.max_pending_s
        for seq in [s for s, (_, t, _) in self._obs.items() if t < deadline]:
            self.dropped["obs_unpaired"] += len(self._obs.pop(seq)[2])
        for key in [k for k, (_, t, _) in self._raw.items() if t < deadline]:
            del self._raw[key]
            self.dropped["raw_unpaired"] += 1

    def pending(self) -> tuple[int, int]:
        """(observations, raw frames) waiting for their partner."""
        return len(self._obs), len(self._raw)

    def _bound(self, table: collections.OrderedDict, what: str) -> None:
        while len(table) > MAX_PENDING:
            table.popitem(last=False)
            self.dropped[what] += 1


def _job(raw: wire.RawFrame, received: float, received_ns: int, obs: wire.Obs) -> Job:
    return Job(raw.camera, raw.image, raw.capture_ns, received_ns, received, obs)
