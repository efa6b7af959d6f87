"""Thread-safe counters and timing series for one process, summarised as a wire message.

Zenoh callbacks run on Zenoh's threads while the daemon's loop runs on its own,
so every update takes one lock. Counter names are dotted, lower case:

    rejected.<topic>.<reason>   messages refused by the wire decoder (WireError.reason)
    received.<topic> / received_bytes.<topic>
    sent.<topic> / sent_bytes.<topic>
    dropped.<what>              frames or observations dropped on purpose (drop-oldest)
    stalls                      control steps with an empty action queue
    gaps.<stream> / gap_frames.<stream>   sequence gaps and how many seqs they skipped

Timing series keep the last ``window`` samples of each stage; names carry the
unit (``encode_ms``).
"""

from __future__ import annotations

import collections
import contextlib
import threading
import time
from collections.abc import Iterator

import numpy as np

from sparc_stream.wire import Telemetry


class Metrics:
    def __init__(self, source: str, window: int = 4096) -> None:
        if window < 1:
            raise ValueError(f"window must be at least 1, got {window}")
        self.source = source
        self._window = window
        self._lock = threading.Lock()
        self._counters: collections.Counter[str] = collections.Counter()
        self._series: dict[str, collections.deque[float]] = {}

    # -------------------------------------------------------------- counters

    def count(self, name: str, n: int = 1) -> int:
        """Add ``n`` to counter ``name``; return its new value."""
        if n < 0:
            raise ValueError(f"counter {name!r}: cannot add {n}")
        with self._lock:
            self._counters[name] += n
            return self._counters[name]

    def reject(self, topic: str, reason: str) -> int:
        """Count one message refused on ``topic``; return how many so far for that reason."""
        with self._lock:
            self._counters["rejected"] += 1
            self._counters[f"rejected.{topic}.{reason}"] += 1
            return self._counters[f"rejected.{topic}.{reason}"]

    def received(self, topic: str, nbytes: int) -> None:
        with self._lock:
            self._counters[f"received.{topic}"] += 1
            self._counters[f"received_bytes.{topic}"] += nbytes

    def sent(self, topic: str, nbytes: int) -> None:
        with self._lock:
            self._counters[f"sent.{topic}"] += 1
            self._counters[f"sent_bytes.{topic}"] += nbytes

    def drop(self, what: str, n: int = 1) -> None:
        self.count(f"dropped.{what}", n)

    def stall(self) -> None:
        self.count("stalls")

    def gap(self, stream: str, missing: int) -> None:
        """Count one sequence gap on ``stream`` that skipped ``missing`` seqs."""
        with self._lock:
            self._counters[f"gaps.{stream}"] += 1
            self._counters[f"gap_frames.{stream}"] += max(0, missing)

    def counter(self, name: str) -> int:
        with self._lock:
            return self._counters[name]

    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counters)

    # -------------------------------------------------------------- timings

    def observe(self, name: str, value: float) -> None:
        """Add one sample to timing series ``name``."""
        with self._lock:
            series = self._series.get(name)
            if series is None:
                series = self._series[name] = collections.deque(maxlen=self._window)
            series.append(float(value))

    @contextlib.contextmanager
    def timer(self, name: str) -> Iterator[None]:
        """Time the block with ``perf_counter`` into series ``name`` (milliseconds)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.observe(name, (time.perf_counter() - t0) * 1e3)

    def series(self, name: str) -> list[float]:
        with self._lock:
            return list(self._series.get(name, ()))

    def summary(self) -> dict[str, dict[str, float]]:
        """name -> {"n", "mean", "p50", "p95", "max"} over each series' window."""
        with self._lock:
            arrays = {k: np.array(v) for k, v in self._series.items() if v}
        return {k: _summarise(a) for k, a in sorted(arrays.items())}

    def snapshot(self, ts: float | None = None) -> Telemetry:
        """The counters and p50/p95 of every series, as a wire message."""
        timings = {}
        for name, s in self.summary().items():
            timings[f"{name}.p50"] = s["p50"]
            timings[f"{name}.p95"] = s["p95"]
        return Telemetry(source=self.source, counters=self.counters(), timings=timings,
                         ts=time.time() if ts is None else ts)


def _summarise(a: np.ndarray) -> dict[str, float]:
    p50, p95 = np.percentile(a, [50, 95])
    return {"n": float(a.size), "mean": float(a.mean()), "p50": float(p50), "p95": float(p95),
            "max": float(a.max())}
