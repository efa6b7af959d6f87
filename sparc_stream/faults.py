"""Seeded network faults on a stream of messages: drop, duplicate, reorder, delay, corrupt.

:class:`Shaper` is what ``sparc relay`` (``sparc_stream.relay``) puts between the
two Zenoh sessions in each direction; it knows nothing of Zenoh. Every message
offered to it (a key, its topic kind, its bytes) is, for the kinds named in
``FaultConfig.kinds``, in this order:

* dropped with probability ``drop``;
* corrupted with probability ``corrupt``: 1 to 3 bytes at random positions XORed
  with a random non-zero byte (the message still goes out);
* duplicated with probability ``duplicate`` (both copies go out back to back);
* reordered by hold-and-swap: with probability ``reorder`` it is held until the
  next message on the same key has gone out, then sent (those two swap); a held
  message nobody overtakes within ``hold_ms`` goes out alone (``hold_expired``);
* delayed by ``delay_ms`` plus a uniform ``[0, jitter_ms)``; messages go out in
  order of their due time, so jitter can reorder them too, as netem's does.

Other kinds (telemetry, by default) pass untouched and at once. With a
:class:`RateLimit` every message of every kind then crosses a link of that rate:
messages leave one after another, each taking ``len * 8 / rate`` seconds (what
``tc ... tbf`` does with a burst of one message), so a stream that does not fit
queues; a message that would take the bytes waiting beyond ``queue_bytes`` is
dropped at the tail (``overflow``), never blocking the sender. The delay above
is added after the link (the propagation delay). The decisions come
from one ``random.Random`` per shaper, seeded with ``seed`` and the shaper's name,
with five draws per faultable message whatever the branch (plus those that pick
the bytes to corrupt), so one message sequence always meets the same faults. Each
action is counted per kind, under the shaper's name: ``<name>.forwarded.<kind>``
(messages sent on, duplicates included) with their bytes in ``<name>.bytes.<kind>``,
``<name>.dropped.<kind>``, and likewise ``corrupted``, ``duplicated``, ``delayed``,
``held``, ``reordered`` (a held message overtaken by the next), ``hold_expired``
and ``overflow`` (dropped at the rate limit's queue bound); each message's time in
the rate limit's queue, its own transmission included, is the timing
``<name>.queue_ms``.
"""

from __future__ import annotations

import collections
import heapq
import itertools
import logging
import math
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from sparc_stream import keys
from sparc_stream.config import ConfigError
from sparc_stream.runtime import unexpected
from sparc_stream.telemetry import Metrics

log = logging.getLogger(__name__)

FAULTABLE = ("obs", "frame", "actions", "control", "telemetry")
Emit = Callable[[str, str, bytes], None]  # (key, kind, payload)


def _rate(help_: str) -> float:
    return field(default=0.0, metadata={"help": f"probability that a message is {help_}"})


@dataclass
class FaultConfig:
    drop: float = _rate("dropped")
    duplicate: float = _rate("sent twice")
    reorder: float = _rate("held and swapped with the next one on its key")
    corrupt: float = _rate("corrupted (1 to 3 of its bytes flipped)")
    delay_ms: float = field(default=0.0, metadata={"help": "fixed delay added to every message"})
    jitter_ms: float = field(default=0.0, metadata={
        "help": "a uniform [0, jitter) delay on top of --delay-ms (can reorder messages)"})
    hold_ms: float = field(default=100.0, metadata={
        "help": "a message held for reordering goes out alone after this long"})
    kinds: tuple[str, ...] = field(default=("obs", "frame", "actions", "control"), metadata={
        "help": f"topic kinds the faults apply to (of {FAULTABLE}); others pass untouched"})
    seed: int = field(default=0, metadata={"help": "seed of the fault decisions"})

    def validate(self) -> None:
        for name in ("drop", "duplicate", "reorder", "corrupt"):
            p = getattr(self, name)
            if not (isinstance(p, (int, float)) and 0.0 <= p <= 1.0):
                raise ConfigError(f"{name}={p!r} is not a probability in [0, 1]")
        for name in ("delay_ms", "jitter_ms", "hold_ms"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name}={v!r} must be a non-negative number")
        unknown = [k for k in self.kinds if k not in FAULTABLE]
        if unknown:
            raise ConfigError(f"kinds: {unknown} are not relayed topic kinds {FAULTABLE}")

    def active(self) -> bool:
        return bool(self.drop or self.duplicate or self.reorder or self.corrupt
                    or self.delay_ms or self.jitter_ms)


@dataclass
class RateLimit:
    """A link of ``kbit`` kbit/s (0: unlimited) with at most ``queue_bytes`` waiting."""

    kbit: float = field(default=0.0, metadata={
        "help": "link rate in kbit/s (1000 bits); 0: unlimited"})
    queue_bytes: int = field(default=256 * 1024, metadata={
        "help": "bytes that may wait for the link (the message on it included); a message "
                "that does not fit is dropped"})

    def validate(self) -> None:
        k = self.kbit
        if not (isinstance(k, (int, float)) and math.isfinite(k) and k >= 0):
            raise ConfigError(f"rate kbit={k!r} must be a non-negative number (0: unlimited)")
        if not (isinstance(self.queue_bytes, int) and self.queue_bytes > 0):
            raise ConfigError(f"queue_bytes={self.queue_bytes!r} must be a positive integer")

    def active(self) -> bool:
        return self.kbit > 0


class Link:
    """The rate limit's queue: when a message offered now leaves it, or None when the
    queue bound drops it. Not thread-safe (the shaper holds its lock)."""

    def __init__(self, rate: RateLimit) -> None:
        rate.validate()
        self.rate = rate
        self._free_at = 0.0  # when the last message accepted has left
        self._waiting: collections.deque[tuple[float, int]] = collections.deque()
        self._queued = 0  # bytes of the messages in _waiting

    def depart(self, now: float, nbytes: int) -> float | None:
        if not self.rate.active():
            return now
        while self._waiting and self._waiting[0][0] <= now:
            self._queued -= self._waiting.popleft()[1]
        if self._queued + nbytes > self.rate.queue_bytes:
            return None
        self._free_at = max(now, self._free_at) + nbytes * 8 / (self.rate.kbit * 1e3)
        self._waiting.append((self._free_at, nbytes))
        self._queued += nbytes
        return self._free_at


def corrupt_bytes(data: bytes, rng: random.Random) -> bytes:
    """``data`` with 1 to 3 bytes XORed with a non-zero byte (positions may repeat)."""
    if not data:
        return data
    out = bytearray(data)
    for _ in range(1 + rng.randrange(3)):
        out[rng.randrange(len(out))] ^= rng.randrange(1, 256)
    return bytes(out)


class Shaper:
    """Applies :class:`FaultConfig` (and a :class:`RateLimit`, if given) to the messages
    offered, sending them on via ``emit``.

    ``offer`` is called from Zenoh callback threads; ``emit`` runs on the shaper's
    own thread, which also releases held and delayed messages when they are due.
    """

    def __init__(self, faults: FaultConfig, emit: Emit, metrics: Metrics, name: str,
                 rate: RateLimit | None = None) -> None:
        faults.validate()
        self.faults = faults
        self._link = Link(rate or RateLimit())
        self.name = name
        self._emit = emit
        self._metrics = metrics
        self._rng = random.Random(f"{faults.seed}:{name}")
        self._order = itertools.count()
        self._due: list[tuple[float, int, str, str, bytes]] = []  # a heap by due time
        self._held: dict[str, tuple[float, str, bytes, int]] = {}  # key -> (deadline, ...)
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"relay-{name}", daemon=True)
        self._thread.start()

    def offer(self, key: str, kind: str, payload: bytes) -> None:
        f = self.faults
        if kind not in f.kinds:
            with self._cond:
                self._transmit(time.monotonic(), 0.0, key, kind, payload)
            return
        with self._cond:
            u_drop, u_corrupt, u_dup, u_reorder = (self._rng.random() for _ in range(4))
            delay = (f.delay_ms + f.jitter_ms * self._rng.random()) / 1e3
            if u_drop < f.drop:
                self._count("dropped", kind)
                return
            if u_corrupt < f.corrupt:
                payload = corrupt_bytes(payload, self._rng)
                self._count("corrupted", kind)
            copies = 2 if u_dup < f.duplicate else 1
            if copies == 2:
                self._count("duplicated", kind)
            if delay > 0:
                self._count("delayed", kind)
            now = time.monotonic()
            held = self._held.pop(key, None)
            if held is not None:  # this one overtakes the held one
                for _ in range(copies):
                    self._transmit(now, delay, key, kind, payload)
                _, hkind, hpayload, hcopies = held
                for _ in range(hcopies):
                    self._transmit(now, delay, key, hkind, hpayload)
                self._count("reordered", hkind)
            elif u_reorder < f.reorder:
                self._held[key] = (now + f.hold_ms / 1e3, kind, payload, copies)
                self._count("held", kind)
                self._cond.notify()
            else:
                for _ in range(copies):
                    self._transmit(now, delay, key, kind, payload)

    def _count(self, action: str, kind: str) -> None:
        self._metrics.count(f"{self.name}.{action}.{kind}")

    def close(self) -> None:
        """Stop the thread; messages still held or delayed are not sent."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(5.0)

    def _transmit(self, now: float, delay: float, key: str, kind: str, payload: bytes) -> None:
        """Through the rate limit's queue (or dropped at its bound), then ``delay`` later out."""
        left = self._link.depart(now, len(payload))
        if left is None:
            self._count("overflow", kind)
            return
        if self._link.rate.active():
            self._metrics.observe(f"{self.name}.queue_ms", (left - now) * 1e3)
        self._push(left + delay, key, kind, payload)

    def _push(self, due: float, key: str, kind: str, payload: bytes) -> None:
        heapq.heappush(self._due, (due, next(self._order), key, kind, payload))
        self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                if self._closed:
                    return
                now = time.monotonic()
                for key in [k for k, h in self._held.items() if h[0] <= now]:
                    _, kind, payload, copies = self._held.pop(key)
                    self._count("hold_expired", kind)
                    for _ in range(copies):
                        self._transmit(now, 0.0, key, kind, payload)
                ready = []
                while self._due and self._due[0][0] <= now:
                    ready.append(heapq.heappop(self._due))
                if not ready:
                    wake = [d[0] for d in self._due[:1]] + [h[0] for h in self._held.values()]
                    self._cond.wait(min([1.0] + [w - now for w in wake]))
                    continue
            for _, _, key, kind, payload in ready:
                self._send(key, kind, payload)

    def _send(self, key: str, kind: str, payload: bytes) -> None:
        try:
            self._emit(key, kind, payload)
        except Exception as e:  # noqa: BLE001  one message lost, the relay goes on
            unexpected(self._metrics, f"relay_{self.name}", f"message on {key}", e)
            return
        self._count("forwarded", kind)
        self._metrics.count(f"{self.name}.bytes.{kind}", len(payload))


def kind_of(key: str) -> str | None:
    """The topic kind of a concrete SPARC key, or None if it is not one."""
    try:
        return keys.parse(key).kind
    except (keys.InvalidKey, keys.InvalidName):
        return None
