"""The edge daemon through its main(cfg) over loopback Zenoh, and `sparc edge`.

Covers what the robot -> edge -> server tests do not: the OpenCV source with and
without a robot state source, a refresh request turning the next frame into a
refresh frame, an encoder error of any type dropping one frame, start-up errors, the
command line and its signals.
"""

from __future__ import annotations

import dataclasses
import logging
import signal
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest
from loopback import local, wait_for

from codec.baselines.synthetic import synthetic_frame
from codec.registry import make_decoder, make_encoder
from edge.daemon import EdgeDaemon, main
from edge.sources import to_rgb
from sparc_stream import cli, keys, session, wire
from sparc_stream.daemon_config import EdgeConfig
from sparc_stream.runtime import Supervisor
from sparc_stream.session import MessagePublisher, ZenohConfig
from sparc_stream.telemetry import Metrics

ROBOT, CAM, SIZE = "robot0", "agentview", 32


class Inbox:
    def __init__(self) -> None:
        self.items: list = []
        self._lock = threading.Lock()

    def __call__(self, msg, key) -> None:
        with self._lock:
            self.items.append(msg)

    def of(self, cls) -> list:
        with self._lock:
            return [m for m in self.items if isinstance(m, cls)]


class Edge:
    """main(cfg) on a thread, with a peer session of the test's connected to it."""

    def __init__(self, cfg: EdgeConfig) -> None:
        self.stop = threading.Event()
        self.rc = None
        self.thread = threading.Thread(target=lambda: setattr(
            self, "rc", main(cfg, stop=self.stop)))
        self.thread.start()

    def close(self) -> int:
        self.stop.set()
        self.thread.join(15)
        assert not self.thread.is_alive()
        return self.rc


@pytest.fixture
def video(tmp_path):
    path = tmp_path / "cam.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 50, (80, 64))
    for t in range(4):
        writer.write(cv2.cvtColor(synthetic_frame(64, 80, t=4 * t), cv2.COLOR_RGB2BGR))
    writer.release()
    cap, frames = cv2.VideoCapture(str(path)), []
    while (got := cap.read())[0]:
        frames.append(to_rgb(got[1], SIZE, SIZE))
    return path, frames


def opencv_config(path, ep: str, **kw) -> EdgeConfig:
    kw.setdefault("codec", "raw")
    return EdgeConfig(robot=ROBOT, cameras=(CAM,), source="opencv", opencv_sources=(str(path),),
                      image_height=SIZE, image_width=SIZE, telemetry_period_s=0.2,
                      zenoh=local(listen=(ep,)), **kw)


def test_opencv_without_a_robot_publishes_its_own_obs_with_a_zero_state(video):
    path, frames = video
    ep = session.loopback()
    cfg = opencv_config(path, ep, state_source="none", capture_fps=20.0, task="watch",
                        instruction="look at the table")
    inbox = Inbox()
    edge = Edge(cfg)
    with session.open_session(local(connect=(ep,))) as zs, \
            session.subscribe(zs, keys.robot_all(ROBOT), inbox, Metrics("t")):

        def paired() -> list[wire.Frame]:
            # The edge publishes from its start: the first frames may be of observations
            # sent before this subscriber was there.
            seqs = {o.seq for o in inbox.of(wire.Obs)}
            return [f for f in inbox.of(wire.Frame) if f.obs_seq in seqs]

        assert wait_for(lambda: len(paired()) >= 3)
        assert edge.close() == 0
    obs = {o.seq: o for o in inbox.of(wire.Obs)}
    for o in obs.values():
        assert o.state.shape == (9,) and not o.state.any()
        assert (o.task, o.instruction, o.cameras) == ("watch", "look at the table", (CAM,))
    decoder = make_decoder("raw")
    for f in paired():
        assert f.camera == CAM and f.capture_ns > 0
        image = decoder.decode(f)
        assert any(np.array_equal(image, want) for want in frames)  # a frame of the video
    seqs = sorted(obs)
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))


@pytest.mark.parametrize("codec", ["raw", "h264"])
def test_opencv_with_a_robot_takes_a_frame_per_robot_obs(video, codec):
    path, frames = video
    ep = session.loopback()
    edge = Edge(opencv_config(path, ep, codec=codec))
    inbox = Inbox()
    with session.open_session(local(connect=(ep,))) as zs, \
            session.subscribe(zs, keys.frame(ROBOT, CAM), inbox, Metrics("t")), \
            session.MessagePublisher(zs, keys.obs(ROBOT)) as pub:
        assert wait_for(lambda: ROBOT in {k.robot for k in session.alive_now(
            zs, keys.all_liveliness(ROBOT))})
        answered = []
        for seq in range(40, 90):  # until the capture thread has frames, obs go unanswered
            pub.put(wire.Obs(seq=seq, capture_ns=time.time_ns(), robot=ROBOT, task="t",
                             instruction="i", state=np.ones(9, np.float32), cameras=(CAM,),
                             height=SIZE, width=SIZE))
            if wait_for(lambda s=seq: s in [f.obs_seq for f in inbox.of(wire.Frame)], 0.5):
                answered.append(seq)
            if len(answered) == 3:
                break
        assert edge.close() == 0
    assert len(answered) == 3
    assert [f.obs_seq for f in inbox.of(wire.Frame)] == answered  # one frame per robot obs
    assert answered == list(range(answered[0], answered[0] + 3))
    # Only the timings the server reads go on the wire: the codec's own stages (h264's
    # convert_ms, a learned codec's per-transform times) would cost a thin uplink more
    # bytes than a SPARC bitstream.
    for frame in inbox.of(wire.Frame):
        assert set(frame.timings) == {"encode_ms", "capture_to_edge_ms", "capture_to_send_ms"}


def test_a_refresh_request_makes_the_next_frame_a_refresh_frame():
    ep = session.loopback()
    cfg = EdgeConfig(robot=ROBOT, cameras=(CAM,), image_height=SIZE, image_width=SIZE,
                     codec="h264", zenoh=local(listen=(ep,)))
    edge = Edge(cfg)
    inbox = Inbox()
    with session.open_session(local(connect=(ep,))) as zs, \
            session.subscribe(zs, keys.frame(ROBOT, CAM), inbox, Metrics("t")), \
            session.raw_publisher(zs, ROBOT, CAM, None, SIZE * SIZE * 3) as raw, \
            session.MessagePublisher(zs, keys.obs(ROBOT)) as obs, \
            session.MessagePublisher(zs, keys.control(ROBOT)) as control:
        assert wait_for(lambda: obs.matching() and raw.matching() and control.matching())

        def step(seq: int) -> wire.Frame:
            raw.put(wire.RawFrame(robot=ROBOT, camera=CAM, seq=seq, capture_ns=time.time_ns(),
                                  image=synthetic_frame(SIZE, SIZE, t=seq)))
            obs.put(wire.Obs(seq=seq, capture_ns=1, robot=ROBOT, task="t", instruction="i",
                             state=np.zeros(9, np.float32), cameras=(CAM,), height=SIZE,
                             width=SIZE))
            assert wait_for(lambda: any(f.obs_seq == seq for f in inbox.of(wire.Frame)))
            return next(f for f in inbox.of(wire.Frame) if f.obs_seq == seq)

        assert [step(s).refresh for s in range(3)] == [True, False, False]
        control.put(wire.Control(robot=ROBOT, camera=CAM, kind="refresh", reason="test gap",
                                 last_good_seq=1))
        time.sleep(0.2)
        assert [step(s).refresh for s in range(3, 5)] == [True, False]
        assert edge.close() == 0


class Crashing:
    """A real H.264 encoder that raises what PyAV might on chosen observations' frames."""

    def __init__(self, inner, fail_at: int) -> None:
        self.inner, self.fail_at, self.calls = inner, fail_at, 0
        self.codec_id, self.model_id, self.weights_hash = "h264", "", ""

    def encode(self, image, state=None):
        self.calls += 1
        if self.calls == self.fail_at:
            raise RuntimeError("avcodec_send_frame failed")
        return self.inner.encode(image, state)

    def request_refresh(self) -> None:
        self.inner.request_refresh()


def test_an_untyped_encoder_error_drops_the_frame_and_the_next_is_a_refresh():
    cfg = EdgeConfig(robot=ROBOT, cameras=(CAM,), image_height=SIZE, image_width=SIZE,
                     codec="h264", zenoh=local(listen=(session.loopback(),)))
    metrics, stop, frames = Metrics("edge"), threading.Event(), Inbox()
    with session.open_session(cfg.zenoh) as zs:
        daemon = EdgeDaemon(cfg, zs, {CAM: Crashing(make_encoder("h264"), fail_at=2)}, metrics)
        sup = Supervisor(stop)
        sub = session.subscribe(zs, keys.frame(ROBOT, CAM), frames, Metrics("t"))
        raw = MessagePublisher(zs, keys.raw(ROBOT, CAM))
        obs = MessagePublisher(zs, keys.obs(ROBOT))
        daemon.start(sup)
        try:
            for seq in range(4):
                raw.put(wire.RawFrame(robot=ROBOT, camera=CAM, seq=seq,
                                      capture_ns=time.time_ns(),
                                      image=synthetic_frame(SIZE, SIZE, t=seq)))
                obs.put(wire.Obs(seq=seq, capture_ns=time.time_ns(), robot=ROBOT, task="t",
                                 instruction="i", state=np.zeros(9, np.float32),
                                 cameras=(CAM,), height=SIZE, width=SIZE))
                time.sleep(0.1)
            assert wait_for(lambda: len(frames.of(wire.Frame)) == 3)
        finally:
            sup.join()
            sub.undeclare()
            raw.close()
            obs.close()
            daemon.close()
    assert sup.failed is None
    assert metrics.counter("errors.encode.RuntimeError") == 1
    assert metrics.counter(f"encode_errors.{CAM}") == 1
    got = [(f.obs_seq, f.refresh) for f in frames.of(wire.Frame)]
    assert got == [(0, True), (2, True), (3, False)]  # obs 1 lost, obs 2 restarts the stream


def test_start_up_errors_are_reported_not_raised(caplog):
    caplog.set_level(logging.ERROR)
    assert main(dataclasses.replace(EdgeConfig(), codec="nope")) == 2
    assert "unknown codec 'nope'" in caplog.text
    assert main(EdgeConfig(codec="jpeg", codec_options={"qualty": 80})) == 2
    assert "takes no option(s) ['qualty']" in caplog.text
    assert main(EdgeConfig(codec="jpeg", codec_weights="w.safetensors")) == 2
    assert "has no weights" in caplog.text
    bad = EdgeConfig(source="opencv", opencv_sources=("/nonexistent.avi",) * 3, codec="raw",
                     zenoh=local(listen=(session.loopback(),)))
    assert main(bad) == 2
    assert "cannot open opencv source '/nonexistent.avi'" in caplog.text


def test_sparc_edge_help_lists_every_option(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["edge", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    names = [f.name for f in dataclasses.fields(EdgeConfig) if f.name != "zenoh"]
    names += [f.name for f in dataclasses.fields(ZenohConfig)]
    for name in names:
        assert "--" + name.replace("_", "-") in text, name
    assert "--config" in text and "opencv" in text


# One handler serves both signals; SIGINT (Ctrl-C) runs with the slow tests.
@pytest.mark.parametrize("sig", [signal.SIGTERM, pytest.param(signal.SIGINT,
                                                             marks=pytest.mark.slow)])
def test_sparc_edge_stops_cleanly_on_a_signal(sig):
    ep = session.loopback()
    argv = [sys.executable, "-m", "sparc_stream.cli", "edge", "--codec", "jpeg", "--mode", "peer",
            "--listen", ep, "--no-multicast-scouting", "--no-gossip-scouting"]
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
    try:
        with session.open_session(local(connect=(ep,))) as zs:
            assert wait_for(lambda: session.alive_now(zs, keys.all_liveliness(ROBOT), 0.2) != [],
                            timeout=30)
            proc.send_signal(sig)
            _, err = proc.communicate(timeout=20)
            # Its session closed: its liveliness token is gone.
            assert wait_for(lambda: session.alive_now(zs, keys.all_liveliness(ROBOT), 0.2) == [])
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert f"{signal.Signals(sig).name}: shutting down" in err and "edge stopped" in err
