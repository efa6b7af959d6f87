"""The fault shaper: seeded decisions, each fault as configured, counted per kind; the rate
limit's link (bytes over time, tail drop at the queue bound)."""

from __future__ import annotations

import threading
import time

import pytest

from sparc_stream.config import ConfigError
from sparc_stream.faults import FaultConfig, Link, RateLimit, Shaper
from sparc_stream.telemetry import Metrics


class Out:
    def __init__(self) -> None:
        self.got: list[tuple[str, bytes, float]] = []
        self._lock = threading.Lock()

    def __call__(self, key: str, kind: str, payload: bytes) -> None:
        with self._lock:
            self.got.append((key, payload, time.monotonic()))

    def wait(self, n: int, timeout: float = 3.0) -> list[bytes]:
        end = time.monotonic() + timeout
        while len(self.got) < n and time.monotonic() < end:
            time.sleep(0.005)
        return [p for _, p, _ in self.got]


def run(faults: FaultConfig, payloads: list[bytes], key="sparc/r/frame/c",
        kind="frame") -> tuple[list[bytes], dict[str, int]]:
    """Offer every payload, wait until nothing more comes out, return what did."""
    out, m = Out(), Metrics("t")
    shaper = Shaper(faults, out, m, "up")
    for p in payloads:
        shaper.offer(key, kind, p)
    time.sleep(faults.hold_ms / 1e3)
    n = -1
    while n != len(out.got):
        n = len(out.got)
        time.sleep(0.05)
    shaper.close()
    return [p for _, p, _ in out.got], m.counters()


MSGS = [bytes([i % 256]) * 40 + i.to_bytes(4, "little") for i in range(2000)]


def test_no_faults_forwards_everything_in_order():
    got, c = run(FaultConfig(), MSGS)
    assert got == MSGS and c == {"up.forwarded.frame": len(MSGS),
                                 "up.bytes.frame": sum(map(len, MSGS))}


def test_rates_are_seeded_and_near_the_configured_probability():
    faults = FaultConfig(drop=0.05, duplicate=0.05, corrupt=0.05, seed=3)
    first, c = run(faults, MSGS)
    again, c2 = run(faults, MSGS)
    assert first == again and c == c2
    for what in ("dropped", "duplicated", "corrupted"):
        assert 60 <= c[f"up.{what}.frame"] <= 140, (what, c)  # 100 expected
    kept = set(MSGS) & set(first)
    assert len(kept) == len(MSGS) - c["up.dropped.frame"] - c["up.corrupted.frame"]
    other, _ = run(FaultConfig(drop=0.05, seed=4), MSGS)
    assert other != first


def test_hold_and_swap_reorders_with_the_next_message_on_the_key():
    got, c = run(FaultConfig(reorder=0.1, seed=1), MSGS)
    assert sorted(got) == sorted(MSGS) and got != MSGS
    assert c["up.reordered.frame"] + c.get("up.hold_expired.frame", 0) == c["up.held.frame"]
    swaps = [i for i in range(len(got) - 1) if MSGS.index(got[i]) > MSGS.index(got[i + 1])]
    assert len(swaps) == c["up.reordered.frame"]
    assert all(MSGS.index(got[i]) == MSGS.index(got[i + 1]) + 1 for i in swaps)


def test_a_held_message_nobody_overtakes_goes_out_after_hold_ms():
    out, m = Out(), Metrics("t")
    shaper = Shaper(FaultConfig(reorder=1.0, hold_ms=50), out, m, "up")
    t0 = time.monotonic()
    shaper.offer("sparc/r/obs", "obs", b"only")
    assert out.wait(1) == [b"only"]
    assert 0.045 <= out.got[0][2] - t0 < 0.5
    shaper.close()
    assert m.counter("up.hold_expired.obs") == 1


def test_delay_and_jitter_and_untouched_kinds():
    out, m = Out(), Metrics("t")
    shaper = Shaper(FaultConfig(delay_ms=80, jitter_ms=20, drop=1.0, kinds=("frame",)), out,
                    m, "down")
    t0 = time.monotonic()
    shaper.offer("sparc/r/telemetry", "telemetry", b"t")  # not a faulted kind: at once
    assert out.wait(1) == [b"t"] and out.got[0][2] - t0 < 0.05
    shaper.offer("sparc/r/frame/c", "frame", b"f")  # dropped
    shaper.close()
    assert m.counters() == {"down.forwarded.telemetry": 1, "down.bytes.telemetry": 1,
                            "down.dropped.frame": 1}
    out, m = Out(), Metrics("t")
    shaper = Shaper(FaultConfig(delay_ms=80, jitter_ms=20), out, m, "down")
    t0 = time.monotonic()
    shaper.offer("sparc/r/control", "control", b"c")
    assert out.wait(1) == [b"c"] and 0.075 <= out.got[0][2] - t0 < 0.3
    shaper.close()


def test_link_sends_at_its_rate_and_drops_at_the_queue_bound():
    # 80 kbit/s = 10 000 bytes/s: 3000 bytes take 0.3 s; 10 000 bytes may wait.
    link = Link(RateLimit(kbit=80, queue_bytes=10_000))
    departures = [link.depart(0.0, 3000) for _ in range(5)]
    assert departures[:3] == pytest.approx([0.3, 0.6, 0.9])
    assert departures[3:] == [None, None]  # 9000 waiting + 3000 > 10 000: tail drop
    assert link.depart(0.31, 3000) == pytest.approx(1.2)  # the first has left: room again
    assert link.depart(0.32, 500) == pytest.approx(1.25)  # 9500 waiting
    assert link.depart(0.32, 1000) is None
    assert link.depart(5.0, 10_000) == pytest.approx(6.0)  # idle link: starts at once
    assert link.depart(5.0, 1) is None
    assert link.depart(9.0, 10_001) is None  # never fits
    assert Link(RateLimit()).depart(3.0, 10**9) == 3.0  # unlimited


def test_shaper_rate_limit_spaces_messages_by_their_bytes_then_adds_the_delay():
    # 400 kbit/s = 50 000 bytes/s: 2500-byte messages leave 50 ms apart, then 30 ms delay.
    out, m = Out(), Metrics("t")
    shaper = Shaper(FaultConfig(delay_ms=30), out, m, "up", RateLimit(kbit=400))
    t0 = time.monotonic()
    for i in range(12):
        shaper.offer("sparc/r/frame/c", "frame", bytes([i]) * 2500)
    got = out.wait(12, timeout=5.0)
    shaper.close()
    assert got == [bytes([i]) * 2500 for i in range(12)]
    for i, (_, _, t) in enumerate(out.got):
        assert t - t0 >= 0.05 * (i + 1) + 0.03 - 0.005, (i, t - t0)  # never before the link
    assert out.got[-1][2] - t0 < 0.63 + 0.5  # 12 x 50 ms + 30 ms, on a loaded machine
    c = m.counters()
    assert c["up.forwarded.frame"] == 12 and c["up.bytes.frame"] == 30_000
    queue = m.summary()["up.queue_ms"]  # time in the queue, own transmission included
    assert queue["n"] == 12 and queue["max"] == pytest.approx(600, abs=30)


def test_shaper_queue_bound_drops_every_kind_and_never_blocks_the_sender():
    # 8 kbit/s = 1000 bytes/s and 2000 bytes may wait: the third message finds no room.
    out, m = Out(), Metrics("t")
    shaper = Shaper(FaultConfig(), out, m, "up", RateLimit(kbit=8, queue_bytes=2000))
    t0 = time.monotonic()
    for kind, key in (("frame", "sparc/r/frame/c"), ("obs", "sparc/r/obs"),
                      ("frame", "sparc/r/frame/c"), ("telemetry", "sparc/r/telemetry")):
        shaper.offer(key, kind, b"x" * 1000)
    assert time.monotonic() - t0 < 0.5  # offering never waits for the link
    assert out.wait(2, timeout=5.0) == [b"x" * 1000] * 2
    shaper.close()
    assert out.got[1][2] - t0 >= 2.0 - 0.005
    c = m.counters()
    assert c["up.overflow.frame"] == 1 and c["up.overflow.telemetry"] == 1
    assert c["up.forwarded.frame"] == c["up.forwarded.obs"] == 1


@pytest.mark.parametrize("bad", [dict(drop=1.5), dict(reorder=-0.1), dict(delay_ms=-1),
                                 dict(jitter_ms=float("nan")), dict(kinds=("raw",))])
def test_bad_fault_configs_are_config_errors(bad):
    with pytest.raises(ConfigError):
        FaultConfig(**bad).validate()


@pytest.mark.parametrize("bad", [dict(kbit=-1), dict(kbit=float("inf")), dict(queue_bytes=0),
                                 dict(queue_bytes=1.5)])
def test_bad_rate_limits_are_config_errors(bad):
    with pytest.raises(ConfigError):
        RateLimit(**bad).validate()
