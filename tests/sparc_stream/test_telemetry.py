from __future__ import annotations

import threading
import time

import pytest

from sparc_stream import wire
from sparc_stream.telemetry import Metrics


def test_counters_by_topic_and_reason():
    m = Metrics("edge:r")
    assert m.reject("frame", "truncated") == 1
    assert m.reject("frame", "truncated") == 2
    m.reject("obs", "version")
    m.received("frame", 100)
    m.received("frame", 50)
    m.sent("actions", 7)
    m.drop("obs")
    m.stall()
    m.gap("agentview", missing=3)
    m.gap("agentview", missing=1)
    c = m.counters()
    assert c["rejected"] == 3
    assert c["rejected.frame.truncated"] == 2 and c["rejected.obs.version"] == 1
    assert c["received.frame"] == 2 and c["received_bytes.frame"] == 150
    assert c["sent.actions"] == 1 and c["sent_bytes.actions"] == 7
    assert c["dropped.obs"] == 1 and c["stalls"] == 1
    assert c["gaps.agentview"] == 2 and c["gap_frames.agentview"] == 4
    assert m.counter("never") == 0


def test_counters_cannot_go_down():
    with pytest.raises(ValueError):
        Metrics("x").count("frames", -1)


def test_counting_from_many_threads_loses_nothing():
    m = Metrics("x")

    def work():
        for _ in range(5000):
            m.count("frames")
            m.received("frame", 2)
            m.observe("t_ms", 1.0)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert m.counter("frames") == 20000
    assert m.counter("received_bytes.frame") == 40000
    assert len(m.series("t_ms")) == 4096  # the window


def test_percentiles():
    m = Metrics("x", window=1000)
    for v in range(1, 101):
        m.observe("decode_ms", v)
    s = m.summary()["decode_ms"]
    assert s["n"] == 100 and s["max"] == 100 and s["mean"] == 50.5
    assert s["p50"] == pytest.approx(50.5) and s["p95"] == pytest.approx(95.05)


def test_window_keeps_the_newest_samples():
    m = Metrics("x", window=10)
    for v in range(100):
        m.observe("t", v)
    assert m.series("t") == list(range(90, 100))
    assert m.summary()["t"]["p50"] == pytest.approx(94.5)


def test_timer_records_milliseconds():
    m = Metrics("x")
    with m.timer("sleep_ms"):
        time.sleep(0.02)
    (v,) = m.series("sleep_ms")
    assert 15 <= v < 1000


def test_snapshot_is_a_wire_message():
    m = Metrics("server:r")
    m.reject("frame", "shape")
    for v in (1.0, 2.0, 3.0):
        m.observe("policy_ms", v)
    snap = m.snapshot(ts=123.0)
    assert isinstance(snap, wire.Telemetry)
    assert snap.source == "server:r" and snap.ts == 123.0
    assert snap.counters["rejected.frame.shape"] == 1
    assert snap.timings == {"policy_ms.p50": 2.0, "policy_ms.p95": pytest.approx(2.9)}
    assert wire.Telemetry.from_bytes(snap.to_bytes()) == snap


def test_empty_metrics_snapshot():
    snap = Metrics("x").snapshot()
    assert snap.counters == {} and snap.timings == {} and snap.ts > 0
