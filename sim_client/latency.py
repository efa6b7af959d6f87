"""How late the answer to an observation arrives, and an emulated slower link.

:class:`DelayEstimate` turns measured round trips (observation published ->
chunk received) into control steps: the robot asks for the next chunk early
enough that it arrives before the queue runs dry, and tells a delay-aware
policy which queued actions it will have executed by then (the committed
prefix of real-time chunking). :class:`ExtraLatency` holds received chunks back
by a fixed or jittered extra delay, so behaviour on a slow uplink can be
measured on one machine (``--extra-latency-ms``).
"""

from __future__ import annotations

import collections
import heapq
import math
import random
import time
from dataclasses import replace

import numpy as np


class DelayEstimate:
    """Round trips in control steps: a high quantile of the last ``window`` measurements
    (``initial_ms`` until the first one), so one fast answer does not make the robot late."""

    def __init__(self, control_freq: float, initial_ms: float = 150.0, window: int = 20,
                 quantile: float = 0.9):
        if control_freq <= 0 or initial_ms < 0 or window < 1 or not 0 < quantile <= 1:
            raise ValueError("need control_freq > 0, initial_ms >= 0, window >= 1, "
                             "0 < quantile <= 1")
        self.control_freq, self.initial_ms, self.quantile = control_freq, initial_ms, quantile
        self._recent: collections.deque[float] = collections.deque(maxlen=window)

    def add(self, roundtrip_ms: float) -> None:
        if math.isfinite(roundtrip_ms) and roundtrip_ms >= 0:
            self._recent.append(roundtrip_ms)

    @property
    def ms(self) -> float:
        if not self._recent:
            return self.initial_ms
        return float(np.quantile(np.asarray(self._recent), self.quantile))

    @property
    def steps(self) -> int:
        """Control steps that pass between publishing an observation and its chunk."""
        return math.ceil(self.ms * self.control_freq / 1000.0 - 1e-9)


class ExtraLatency:
    """Delays each received answer by ``extra_ms`` plus uniform jitter in ``[0, jitter_ms]``
    (seeded), keeping their order of release by due time; the answer's ``received`` time
    becomes its release time, so measured round trips include the emulated delay."""

    def __init__(self, extra_ms: float = 0.0, jitter_ms: float = 0.0, seed: int = 0):
        if extra_ms < 0 or jitter_ms < 0:
            raise ValueError(f"extra latency {extra_ms} ms and jitter {jitter_ms} ms must be "
                             f">= 0")
        self.extra_s, self.jitter_s = extra_ms / 1e3, jitter_ms / 1e3
        self._rng = random.Random(seed)
        self._held: list = []
        self._n = 0

    @property
    def active(self) -> bool:
        return self.extra_s > 0 or self.jitter_s > 0

    def release(self, answers: list, now: float | None = None) -> list:
        """Take newly received ``answers``; return those now due, oldest due first."""
        if not self.active:
            return answers
        for a in answers:
            due = a.received + self.extra_s + self._rng.uniform(0.0, self.jitter_s)
            heapq.heappush(self._held, (due, self._n, a))
            self._n += 1
        now = time.perf_counter() if now is None else now
        out = []
        while self._held and self._held[0][0] <= now:
            due, _, a = heapq.heappop(self._held)
            out.append(replace(a, received=due))
        return out

    def clear(self) -> None:
        self._held.clear()
