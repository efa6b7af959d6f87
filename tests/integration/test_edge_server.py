"""Robot -> edge -> server -> robot over real Zenoh sessions on 127.0.0.1.

A scripted robot publishes raw frames and observations; the edge and the server
run through their ``main(cfg)`` on threads. The frames on the wire are checked
against the codec run locally, the server's decoded images against the codec's
own decode of those frames, actions against the obs seqs, and telemetry.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
from stream_fixtures import (
    CAMERAS,
    ROBOT,
    SIZE,
    Daemon,
    Endpoints,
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

from codec.registry import make_decoder, make_encoder
from edge.daemon import main as edge_main
from server.daemon import main as server_main
from sparc_stream import keys, session
from sparc_stream.telemetry import Metrics

pytestmark = pytest.mark.usefixtures("one_torch_thread")


class Wiretap:
    """Every frame the edge publishes, as the server receives it."""

    def __init__(self, zs) -> None:
        self.frames: dict[str, list] = {c: [] for c in CAMERAS}
        self._lock = threading.Lock()
        self._sub = session.subscribe(zs, keys.all_frames(ROBOT), self._on, Metrics("tap"))

    def _on(self, frame, key) -> None:
        with self._lock:
            self.frames[key.camera].append(frame)

    def close(self) -> None:
        self._sub.undeclare()


def local_codec(codec: str, cam: str):
    kw = {"camera": cam} if codec in ("sparc", "hyperprior") else {}
    return make_encoder(codec, **kw), make_decoder(codec, **kw)


@pytest.mark.parametrize(("codec", "batch"), [("jpeg", False), ("sparc", False),
                                              ("sparc", True)])
def test_frames_decode_as_the_codec_does_and_every_obs_is_answered(codec, batch):
    """One camera at a time, or with --batch-cameras one observation's cameras through the
    learned codec's transforms together: the same bytes and images either way."""
    steps = 4 if codec == "sparc" else 6
    ep = Endpoints()
    policy = RecordingPolicy(tiny_policy())
    with session.open_session(local(listen=(ep.robot,))) as zs:
        robot, tap = Robot(zs), Wiretap(zs)
        edge = Daemon(edge_main, ep.edge_config(codec, batch_cameras=batch))
        # One after the other: codec.zoo.initial_model seeds torch's global RNG, and two
        # threads building the fixed-seed model at once would get different weights.
        assert wait_for(lambda: robot.alive("edge"))
        server = Daemon(server_main, ep.server_config(codec, batch_cameras=batch),
                        policy=policy)
        try:
            assert wait_for(lambda: robot.alive("server") and edge_heard_server(robot))
            answers = [robot.step(seq) for seq in range(steps)]
            # Telemetry is periodic: wait for the reports that cover every step.
            assert wait_for(lambda: all(
                robot.counters("edge").get(f"encoded.{c}", 0) >= steps for c in CAMERAS)
                and robot.counters("server").get("sent.actions", 0) >= steps)
            edge_counters, server_counters = robot.counters("edge"), robot.counters("server")
        finally:
            rcs = (server.close(), edge.close())
            tap.close()
            robot.close()
    assert rcs == (0, 0)

    assert [a.obs_seq if a is not None else None for a in answers] == list(range(steps))
    for a in answers:
        assert a.actions.shape == (8, 7) and a.actions.dtype == np.float32
        assert a.server_id == "test-server"
        for cam in CAMERAS:
            for stage in ("encode_ms", "network_ms", "decode_ms", "latent_bytes"):
                assert f"{stage}.{cam}" in a.timings, (stage, cam)
        assert a.timings["policy_ms"] > 0 and a.timings["capture_to_actions_ms"] > 0

    seen = policy.by_seq()
    assert sorted(seen) == list(range(steps))
    for cam in CAMERAS:
        wire_frames = tap.frames[cam]
        assert [f.obs_seq for f in wire_frames] == list(range(steps))
        enc, dec = local_codec(codec, cam)
        for step, got in enumerate(wire_frames):
            # The edge encoded the robot's frame with the robot's state: the same bytes.
            if got.refresh:
                enc.request_refresh()
            mine = enc.encode(frame_of(cam, step), state_of(step))
            assert (mine.payload, mine.refresh, mine.state_checksum) == (
                got.payload, got.refresh, got.state_checksum), (cam, step)
            # The server's decoded image is the codec's own decode of that frame.
            np.testing.assert_array_equal(seen[step].images[cam], dec.decode(got, state_of(step)))
        np.testing.assert_array_equal(seen[0].state, state_of(0))

    for cam in CAMERAS:
        assert edge_counters[f"encoded.{cam}"] >= steps
        assert server_counters[f"decoded.{cam}"] >= steps
    assert server_counters["observations_complete"] >= steps
    assert server_counters["sent.actions"] >= steps
    assert edge_counters.get("rejected", 0) == server_counters.get("rejected", 0) == 0
    assert seen[0].images[CAMERAS[0]].shape == (SIZE, SIZE, 3)
