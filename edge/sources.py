"""Where the edge's camera frames come from.

* ``zenoh``: the sim's (or a robot driver's) :class:`~sparc_stream.wire.RawFrame`
  messages on ``sparc/<robot>/raw/<camera>``; on one host they arrive through
  Zenoh shared memory (the sender uses ``session.raw_publisher``). The daemon
  subscribes to them itself and pairs them with their Obs (``edge.pairing``).
* ``opencv``: :class:`OpenCVSource`, one ``cv2.VideoCapture`` per camera (a device
  index, a video file or a stream URL), read continuously on its own thread so
  the edge always encodes the newest frame rather than one queued in the
  driver's buffer; frames are converted to RGB and resized to the configured
  size. A video file is paced at its own frame rate and replayed when it ends
  (``loop``).
"""

from __future__ import annotations

import logging
import pathlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from sparc_stream.telemetry import Metrics

log = logging.getLogger(__name__)

REOPEN_AFTER = 50  # consecutive failed reads before a capture is reopened
RETRY_S = 0.02


class SourceError(RuntimeError):
    """A camera could not be opened; the text names it and what was tried."""


@dataclass(frozen=True)
class Captured:
    image: np.ndarray  # HxWx3 uint8 RGB at the configured size
    capture_ns: int  # wall clock when the frame was read
    index: int  # frames read from this camera so far


def open_spec(spec: str) -> int | str:
    """``"0"`` is device 0; anything else is a file path or a URL, as VideoCapture takes it."""
    return int(spec) if spec.isdigit() else spec


def to_rgb(frame: np.ndarray, height: int, width: int) -> np.ndarray:
    """A VideoCapture frame (BGR, BGRA or grey) as HxWx3 RGB uint8 of the given size."""
    if frame.dtype != np.uint8:
        raise SourceError(f"camera frame of dtype {frame.dtype}, expected uint8")
    if frame.ndim == 2:
        rgb = cv2.cvtColor(frame, cv2.COLOR_GRAY2RGB)
    elif frame.ndim == 3 and frame.shape[2] == 4:
        rgb = cv2.cvtColor(frame, cv2.COLOR_BGRA2RGB)
    elif frame.ndim == 3 and frame.shape[2] == 3:
        rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
    else:
        raise SourceError(f"camera frame of shape {frame.shape} is not an image")
    h, w = rgb.shape[:2]
    if (h, w) != (height, width):
        # INTER_AREA averages when shrinking (no aliasing); it is bilinear-like when growing.
        rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(rgb)


class OpenCVSource:
    def __init__(self, cameras: tuple[str, ...], specs: tuple[str, ...], height: int, width: int,
                 metrics: Metrics, loop: bool = True,
                 capture: Callable[[Any], Any] = cv2.VideoCapture) -> None:
        if len(cameras) != len(specs):
            raise SourceError(f"{len(specs)} opencv sources for cameras {list(cameras)}")
        self.cameras = cameras
        self.specs = dict(zip(cameras, specs, strict=True))
        self.height, self.width = height, width
        self.loop = loop
        self._metrics = metrics
        self._capture = capture
        self._caps: dict[str, Any] = {}
        self._latest: dict[str, Captured] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def start(self) -> None:
        """Open every camera (all or none) and start reading."""
        try:
            for cam in self.cameras:
                self._caps[cam] = self._open(cam)
        except SourceError:
            self.close()
            raise
        for cam in self.cameras:
            t = threading.Thread(target=self._read_loop, args=(cam,), name=f"opencv-{cam}",
                                 daemon=True)
            t.start()
            self._threads.append(t)

    def latest(self, camera: str) -> Captured | None:
        """The newest frame of ``camera``, or None before its first frame."""
        with self._lock:
            return self._latest.get(camera)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        for cap in self._caps.values():
            cap.release()
        self._caps.clear()

    # ------------------------------------------------------------------ reading

    def _open(self, cam: str) -> Any:
        spec = self.specs[cam]
        cap = self._capture(open_spec(spec))
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"camera {cam!r}: cannot open opencv source {spec!r} "
                              "(device index, video file or stream URL)")
        log.info("camera %s: opened %r", cam, spec)
        return cap

    def _is_file(self, cam: str) -> bool:
        spec = self.specs[cam]
        return not spec.isdigit() and pathlib.Path(spec).is_file()

    def _read_loop(self, cam: str) -> None:
        cap = self._caps[cam]
        is_file = self._is_file(cam)
        fps = cap.get(cv2.CAP_PROP_FPS) if is_file else 0.0
        period = 1.0 / fps if 0 < fps < 1000 else (1.0 / 30 if is_file else 0.0)
        failures, index = 0, 0
        while not self._stop.is_set():
            t0 = time.perf_counter()
            ok, frame = cap.read()
            if not ok and is_file and self.loop:
                cap.set(cv2.CAP_PROP_POS_FRAMES, 0)  # replay from the start
                ok, frame = cap.read()
            if not ok or frame is None:
                if is_file and not self.loop:
                    log.info("camera %s: video file %s ended; keeping its last frame", cam,
                             self.specs[cam])
                    return
                failures += 1
                n = self._metrics.count(f"capture_errors.{cam}")
                if n <= 3 or n % 100 == 0:
                    log.warning("camera %s: read failed (%d so far)", cam, n)
                if failures >= REOPEN_AFTER:
                    cap = self._reopen(cam, cap)
                    failures = 0
                self._stop.wait(RETRY_S)
                continue
            failures = 0
            try:
                image = to_rgb(frame, self.height, self.width)
            except SourceError as e:  # a driver handing over something that is not a picture
                n = self._metrics.count(f"capture_errors.{cam}")
                if n <= 3 or n % 100 == 0:
                    log.warning("camera %s: %s (%d so far)", cam, e, n)
                continue
            captured = Captured(image, time.time_ns(), index)
            index += 1
            with self._lock:
                self._latest[cam] = captured
            self._metrics.count(f"captured.{cam}")
            if period:
                self._stop.wait(max(0.0, period - (time.perf_counter() - t0)))

    def _reopen(self, cam: str, cap: Any) -> Any:
        cap.release()
        try:
            cap = self._open(cam)
        except SourceError as e:
            log.warning("%s; retrying", e)
            return cap  # a released capture: reads fail and we come back here
        self._caps[cam] = cap
        self._metrics.count(f"capture_reopened.{cam}")
        return cap
