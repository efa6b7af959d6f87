"""Frames lost between edge and server: the server says so and the robot re-observes at once.

Robot, edge, relay and server are real Zenoh sessions on loopback, the daemons run
their ``main``; the relay drops 10 % of the frames (seeded). The robot steps as a
lockstep robot does, waiting for each observation's answer or for the server's
``ObsDropped`` notice. Before the notices, each lost observation cost the robot its
whole ``obs_timeout_s`` (2 s by default); here every one ends in a notice well inside it.
"""

from __future__ import annotations

import statistics
import time

import pytest
from relay_rig import RelayedStream
from stream_fixtures import Robot, one_torch_thread, wait_for  # noqa: F401  (a fixture)

from sparc_stream.daemon_config import SimConfig
from sparc_stream.faults import FaultConfig

OBSERVATIONS = 60
OBS_TIMEOUT_S = SimConfig().obs_timeout_s  # what a lost observation cost before


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def step(robot: Robot, seq: int) -> tuple[str, float]:
    """Publish ``seq``; wait for its answer or notice: ("answered" | reason | "none", s)."""
    t0 = time.perf_counter()
    robot.publish(seq)
    wait_for(lambda: seq in robot.answered() or seq in robot.told_dropped(), OBS_TIMEOUT_S)
    waited = time.perf_counter() - t0
    if seq in robot.answered():
        return "answered", waited
    notice = robot.told_dropped().get(seq)
    return (notice.reason if notice is not None else "none"), waited


def test_lost_frames_end_in_a_notice_well_before_the_robots_timeout():
    faults = FaultConfig(drop=0.1, kinds=("frame",), seed=3)
    with RelayedStream("h264", faults, directions=("up",)) as rs:
        outcomes = [step(rs.robot, seq) for seq in range(OBSERVATIONS)]
    counters = rs.relay_counters
    assert rs.rcs == [0, 0]
    dropped = [(r, w) for r, w in outcomes if r != "answered"]
    waits = [w for _, w in dropped]
    answered = [w for r, w in outcomes if r == "answered"]
    print(f"\n{len(answered)} answered (median {statistics.median(answered) * 1e3:.0f} ms), "
          f"{len(dropped)} told dropped: {sorted({r for r, _ in dropped})}, wait median "
          f"{statistics.median(waits) * 1e3:.0f} ms max {max(waits) * 1e3:.0f} ms "
          f"(obs_timeout_s {OBS_TIMEOUT_S} s); relay dropped {counters.get('up.dropped.frame')}")
    assert counters.get("up.dropped.frame", 0) >= 3, counters
    assert len(dropped) >= 3, outcomes
    assert "none" not in {r for r, _ in dropped}, outcomes  # no observation waited it out
    assert "frames_overdue" in {r for r, _ in dropped}, outcomes  # the lost frame itself
    assert max(waits) < OBS_TIMEOUT_S / 2, outcomes
