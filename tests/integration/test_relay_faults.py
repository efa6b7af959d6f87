"""Faults on the real path: 5 % loss and 5 % reordering between edge and server.

Robot, edge, relay and server are real Zenoh sessions on loopback and the
daemons run their ``main``; the robot publishes at a fixed rate, as a realtime
robot does. Every image the policy received must be the encoder's own
reconstruction of that frame (never a decode against the wrong state), and each
outage must end within ``RECOVER_WITHIN`` observations of its last fault,
through the refresh protocol (a key frame for H.264).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from relay_rig import (
    RelayedEndpoints,
    Tap,
    faulted_observations,
    recoveries,
    stream,
    summary,
    truth,
)
from stream_fixtures import (
    CAMERAS,
    Daemon,
    RecordingPolicy,
    Robot,
    edge_heard_server,
    frame_of,
    local,
    one_torch_thread,  # noqa: F401  (a fixture)
    state_of,
    tiny_policy,
    wait_for,
)

from edge.daemon import main as edge_main
from server.daemon import main as server_main
from sparc_stream import session
from sparc_stream.faults import FaultConfig

OBSERVATIONS = 150
PERIOD_S = 0.05  # 20 Hz, the control rate
# Observations from the last fault to the first answer after it: the gap is seen at the
# next frame, then the refresh request goes to the edge and the refresh frame comes back
# through encode, decode and the policy, about two service latencies. 3 on a host that
# answers within a period; a slower host gets the observations its latency adds.
RECOVER_WITHIN = 3
LOOP = 20  # the synthetic scene repeats its motion every LOOP steps


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def image_of(cam: str, seq: int) -> np.ndarray:
    return frame_of(cam, seq % LOOP)


def state_at(seq: int) -> np.ndarray:
    return state_of(seq % LOOP)


@pytest.mark.parametrize("codec", ["hyperprior", "h264"])
def test_loss_and_reordering_never_decode_wrong_and_recover_by_refresh(codec):
    ep = RelayedEndpoints()
    faults = FaultConfig(drop=0.05, reorder=0.05, kinds=("obs", "frame"), seed=10)
    policy = RecordingPolicy(tiny_policy())
    seqs = range(OBSERVATIONS)
    with session.open_session(local(listen=(ep.robot,))) as zs, ep.relay(faults, ("up",)) as relay:
        robot, edge_tap = Robot(zs), Tap(zs)
        edge = Daemon(edge_main, ep.edge_config(codec))
        assert wait_for(lambda: robot.alive("edge"))
        with session.open_session(local(connect=(ep.relay_server,))) as ss:
            server_tap = Tap(ss)
            server = Daemon(server_main, ep.server_config(codec), policy=policy)
            try:
                assert wait_for(lambda: robot.alive("server") and edge_heard_server(robot))
                stream(robot, seqs, PERIOD_S, step_of=lambda s: s % LOOP)
                wait_for(lambda: OBSERVATIONS - 1 in robot.answered(), timeout=3.0)
                server_counters = robot.counters("server")
            finally:
                rcs = (server.close(), edge.close())
                server_tap.close()
                edge_tap.close()
                robot.close()
        counters = relay.counters()
    assert rcs == (0, 0)

    # Faults were injected, as seen from outside the relay too.
    assert counters.get("up.dropped.frame", 0) and counters.get("up.reordered.frame", 0), counters
    assert counters.get("up.dropped.obs", 0) and counters.get("up.reordered.obs", 0), counters
    faulted = faulted_observations(seqs, edge_tap, server_tap)
    assert len(faulted) >= 10, faulted

    # Zero frames decoded against the wrong state.
    expected = truth(codec, edge_tap, image_of, state_at)
    seen = policy.by_seq()
    for seq, observation in seen.items():
        np.testing.assert_array_equal(observation.state, state_at(seq))
        for cam in CAMERAS:
            assert np.array_equal(observation.images[cam], expected[(seq, cam)]), (seq, cam)

    # Every outage ends within RECOVER_WITHIN observations of its last fault (more on a
    # host whose answers take longer than a period).
    latency_s = robot.median_latency_s()
    bound = max(RECOVER_WITHIN, 1 + math.ceil(2 * latency_s / PERIOD_S))
    answered = set(robot.answered())
    got, unexplained = recoveries(seqs, answered, faulted, bound)
    stats = summary(got)
    print(f"\n{codec}: {len(answered)}/{OBSERVATIONS} answered, {len(faulted)} faulted, "
          f"recovery {stats} (bound {bound}, median latency {latency_s * 1e3:.0f} ms), "
          f"values {got}, unexplained {unexplained}\nrelay {counters}")
    assert not unexplained, (unexplained, sorted(faulted))
    assert stats["max"] <= bound, (got, stats, latency_s)
    assert all(server_counters.get(f"refresh_requested.{c}", 0) for c in CAMERAS)
