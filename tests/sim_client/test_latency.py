"""Round trips in control steps, the emulated extra latency, and the committed prefix."""

from __future__ import annotations

import numpy as np
import pytest

from sim_client.action_queue import ActionQueue
from sim_client.latency import DelayEstimate, ExtraLatency
from sim_client.link import Answer


def test_delay_in_steps_follows_a_high_quantile_of_recent_round_trips():
    d = DelayEstimate(control_freq=20.0, initial_ms=150.0, window=5)
    assert d.steps == 3  # 150 ms at 20 Hz, before any measurement
    for ms in (40, 45, 50, 48, 260):  # one slow answer among fast ones
        d.add(ms)
    assert d.steps == 4  # 0.9 quantile ~178 ms: the robot plans for the slow case
    for ms in (40, 41, 42, 43, 44):  # the slow one leaves the window
        d.add(ms)
    assert d.steps == 1
    d.add(float("nan"))
    assert d.steps == 1
    with pytest.raises(ValueError):
        DelayEstimate(control_freq=0)


def _answer(seq: int, received: float) -> Answer:
    from sparc_stream import wire

    msg = wire.Actions(robot="r", obs_seq=seq, actions=np.zeros((2, 7), np.float32),
                       timings={}, server_id="s")
    return Answer(msg, received)


def test_extra_latency_holds_answers_back_and_restamps_them():
    extra = ExtraLatency(extra_ms=100.0)
    assert extra.release([_answer(1, 10.0)], now=10.05) == []
    assert extra.release([_answer(2, 10.06)], now=10.099) == []
    out = extra.release([], now=10.2)
    assert [a.msg.obs_seq for a in out] == [1, 2]
    assert [round(a.received, 3) for a in out] == [10.1, 10.16]
    jittered = ExtraLatency(extra_ms=0.0, jitter_ms=50.0, seed=3)
    released = jittered.release([_answer(i, 0.0) for i in range(20)], now=1.0)
    delays = [a.received for a in released]
    assert delays == sorted(delays) and 0 < min(delays) and max(delays) <= 0.05
    none = ExtraLatency()
    batch = [_answer(1, 0.0)]
    assert none.release(batch) is batch


def test_the_committed_prefix_is_what_the_queue_will_execute_next():
    q = ActionQueue(chunk_size=8, chunk_size_threshold=0.5, aggregation="latest_only")
    actions = np.arange(8 * 7, dtype=np.float32).reshape(8, 7)
    q.add_chunk(0, actions)
    q.pop()
    q.pop()
    np.testing.assert_array_equal(q.peek(3), actions[2:5])
    assert len(q.peek(20)) == 6  # no more than is queued
    assert q.peek(0).shape[0] == 0
    # Asking early: a round trip of 5 steps + 1 asks at 6 left, the fixed threshold at 4.
    assert q.needs_observation(6) and not q.needs_observation(0)
