"""The OpenCV frame source: devices, files and URLs as RGB frames of the configured size;
frames age out, and a frozen or dead camera is reported and restarted."""

from __future__ import annotations

import functools
import threading
import time

import cv2
import loopback
import numpy as np
import pytest

from codec.baselines.synthetic import synthetic_frame
from edge.sources import OpenCVSource, SourceError, open_spec, to_rgb
from sparc_stream.telemetry import Metrics

H, W = 32, 48


# Sources answer within a few frames: a shorter default wait than the daemons'.
wait_for = functools.partial(loopback.wait_for, timeout=5.0)


@pytest.fixture
def video(tmp_path):
    """A 5-frame MJPG file at 50 fps, 96x80, and the RGB frames OpenCV reads back from it."""
    path = tmp_path / "cam.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 50, (96, 80))
    assert writer.isOpened()
    for t in range(5):
        writer.write(cv2.cvtColor(synthetic_frame(80, 96, t=3 * t), cv2.COLOR_RGB2BGR))
    writer.release()
    cap, frames = cv2.VideoCapture(str(path)), []
    while (got := cap.read())[0]:
        frames.append(to_rgb(got[1], H, W))
    cap.release()
    assert len(frames) == 5
    return path, frames


def test_to_rgb_converts_channel_order_and_size():
    bgr = np.zeros((80, 96, 3), np.uint8)
    bgr[..., 0] = 255  # blue in OpenCV's order
    rgb = to_rgb(bgr, H, W)
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
    assert (rgb[..., 2] == 255).all() and (rgb[..., :2] == 0).all()
    assert to_rgb(np.full((H, W), 9, np.uint8), H, W).shape == (H, W, 3)
    assert to_rgb(np.zeros((H, W, 4), np.uint8), H, W).shape == (H, W, 3)
    with pytest.raises(SourceError, match="not an image"):
        to_rgb(np.zeros((H, W, 2), np.uint8), H, W)
    with pytest.raises(SourceError, match="dtype float32"):
        to_rgb(np.zeros((H, W, 3), np.float32), H, W)


def test_specs_name_a_device_index_or_a_path():
    assert open_spec("0") == 0 and open_spec("12") == 12
    assert open_spec("rtsp://10.0.0.3/stream") == "rtsp://10.0.0.3/stream"


def test_a_camera_that_does_not_open_names_itself(tmp_path):
    src = OpenCVSource(("front", "wrist"), (str(tmp_path / "none.avi"), "x"), H, W, Metrics("t"))
    with pytest.raises(SourceError, match="camera 'front': cannot open opencv source .*none.avi"):
        src.start()


def test_a_video_file_plays_in_a_loop_at_the_configured_size(video):
    path, frames = video
    metrics = Metrics("t")
    src = OpenCVSource(("front",), (str(path),), H, W, metrics, loop=True)
    src.start()
    try:
        assert wait_for(lambda: metrics.counter("captured.front") >= 8)  # past the 5th frame
        got = src.latest("front")
    finally:
        src.close()
    assert got.image.shape == (H, W, 3) and got.capture_ns > 0 and got.index >= 7
    assert any(np.array_equal(got.image, f) for f in frames)
    assert metrics.counter("capture_errors.front") == 0


def test_without_loop_the_last_frame_ages_out(video):
    # It used to stay forever: a camera that stopped fed its last frame to the policy.
    path, frames = video
    metrics = Metrics("t")
    src = OpenCVSource(("front",), (str(path),), H, W, metrics, loop=False, max_age_s=0.3)
    src.start()
    try:
        assert wait_for(lambda: metrics.counter("camera_ended.front") == 1)
        got = src.latest("front")
        np.testing.assert_array_equal(got.image, frames[-1])  # young enough, still served
        assert wait_for(lambda: src.latest("front") is None, timeout=1.0)
        time.sleep(0.3)
    finally:
        src.close()
    assert metrics.counter("captured.front") == 5 and metrics.counter("stale.front") >= 1
    assert metrics.counter("camera_restarts.front") == 0  # an ended file is not restarted


class FreezableCapture:
    """A camera at ~100 fps whose first opening freezes in read() once ``freeze`` is set
    (until ``thaw``); opened again, it is a healthy camera. Injected through ``capture=``."""

    freeze, thaw = threading.Event(), threading.Event()
    opened: list = []

    def __init__(self, spec) -> None:
        self.first = not FreezableCapture.opened
        FreezableCapture.opened.append(self)
        self.n = 0

    def isOpened(self) -> bool:
        return True

    def read(self):
        if self.first and FreezableCapture.freeze.is_set():
            FreezableCapture.thaw.wait(10)
        time.sleep(0.01)
        self.n += 1
        return True, np.full((10, 10), self.n % 256, np.uint8)

    def get(self, prop):
        return 0.0

    def release(self) -> None:
        pass


def test_a_camera_frozen_mid_stream_is_detected_within_its_age_and_restarted():
    FreezableCapture.opened, age = [], 0.3
    FreezableCapture.freeze.clear()
    FreezableCapture.thaw.clear()
    metrics = Metrics("t")
    src = OpenCVSource(("front",), ("0",), H, W, metrics, capture=FreezableCapture,
                       max_age_s=age)
    src.start()
    try:
        assert wait_for(lambda: metrics.counter("captured.front") >= 10)
        FreezableCapture.freeze.set()
        frozen = time.time_ns()
        seen = []
        while metrics.counter("camera_stalled.front") == 0 and time.time_ns() - frozen < 5e9:
            got = src.latest("front")
            if got is not None:
                seen.append((time.time_ns(), got.capture_ns))
            time.sleep(0.005)
        detected = (time.time_ns() - frozen) / 1e9
        # Never served older than the age; stall reported within age + one watchdog period.
        assert all(now - cap <= age * 1e9 for now, cap in seen)
        assert detected <= age * 1.25 + 0.15, detected
        assert wait_for(lambda: metrics.counter("camera_restarts.front") == 1)
        assert wait_for(lambda: src.latest("front") is not None)  # the fresh capture's frames
        assert len(FreezableCapture.opened) == 2
    finally:
        FreezableCapture.thaw.set()
        src.close()


class DyingCapture(FreezableCapture):
    def read(self):
        if self.first and self.n >= 5:
            raise RuntimeError("driver crashed")
        return super().read()


def test_a_capture_thread_that_dies_is_reported_and_restarted():
    FreezableCapture.opened = []
    FreezableCapture.freeze.clear()
    metrics = Metrics("t")
    src = OpenCVSource(("front",), ("0",), H, W, metrics, capture=DyingCapture, max_age_s=0.3)
    src.start()
    try:
        assert wait_for(lambda: metrics.counter("camera_died.front") == 1)
        assert wait_for(lambda: metrics.counter("camera_restarts.front") == 1)
        assert wait_for(lambda: src.latest("front") is not None)
    finally:
        src.close()


class FlakyCapture:
    """A device whose first opening only fails to read; opened again, it gives grey frames."""

    opened: list = []

    def __init__(self, spec) -> None:
        self.fail = 10**6 if not FlakyCapture.opened else 0
        FlakyCapture.opened.append(spec)

    def isOpened(self) -> bool:
        return True

    def read(self):
        if self.fail > 0:
            self.fail -= 1
            return False, None
        return True, np.full((10, 10), 128, np.uint8)

    def get(self, prop):
        return 0.0

    def release(self) -> None:
        pass


def test_failed_reads_are_counted_and_the_device_reopened():
    FlakyCapture.opened = []
    metrics = Metrics("t")
    # An age past the reopen time: this is the reader's own reopen, not the watchdog's restart.
    src = OpenCVSource(("front",), ("0",), H, W, metrics, capture=FlakyCapture, max_age_s=30)
    assert src.latest("front") is None
    src.start()
    try:
        assert wait_for(lambda: src.latest("front") is not None, timeout=10)
    finally:
        src.close()
    assert metrics.counter("capture_errors.front") >= 50
    assert metrics.counter("capture_reopened.front") >= 1
    assert FlakyCapture.opened[:2] == [0, 0]  # device index 0, opened again
    assert (src.latest("front").image == 128).all()
