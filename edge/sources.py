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

A frozen image must never reach the policy as if it were live: ``latest()``
returns a frame only while it is younger than ``max_age_s`` (else None, counted
as ``stale.<cam>``). A watchdog checks every camera a few times per
``max_age_s``: a capture thread that died (``camera_died.<cam>``) or gave no
frame for ``max_age_s`` (``camera_stalled.<cam>``) is logged and restarted on
a fresh capture, after a backoff that doubles per failed restart up to
``MAX_BACKOFF_S`` (``camera_restarts.<cam>``). A video file that ended without
``loop`` is reported once and left ended.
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
MIN_BACKOFF_S, MAX_BACKOFF_S = 0.1, 5.0  # between restarts of a stalled or dead camera
CHECKS_PER_AGE = 4  # watchdog checks per max_age_s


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
                 capture: Callable[[Any], Any] = cv2.VideoCapture,
                 max_age_s: float = 1.0) -> None:
        if len(cameras) != len(specs):
            raise SourceError(f"{len(specs)} opencv sources for cameras {list(cameras)}")
        if not max_age_s > 0:
            raise SourceError(f"max_age_s={max_age_s} must be positive")
        self.max_age_s = max_age_s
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
        self._readers: dict[str, threading.Thread] = {}
        self._generation = dict.fromkeys(cameras, 0)  # a restarted reader outranks the old one
        self._started = dict.fromkeys(cameras, 0)  # time.time_ns() the current reader started
        self._ended: set[str] = set()  # video files that ended without loop
        self._backoff = dict.fromkeys(cameras, MIN_BACKOFF_S)
        self._retry_at = dict.fromkeys(cameras, 0.0)  # perf_counter of the next restart

    def start(self) -> None:
        """Open every camera (all or none) and start reading."""
        try:
            for cam in self.cameras:
                self._caps[cam] = self._open(cam)
        except SourceError:
            self.close()
            raise
        for cam in self.cameras:
            self._start_reader(cam)
        t = threading.Thread(target=self._watch_loop, name="opencv-watchdog", daemon=True)
        t.start()
        self._threads.append(t)

    def latest(self, camera: str) -> Captured | None:
        """The newest frame of ``camera`` if younger than ``max_age_s``, else None."""
        with self._lock:
            got = self._latest.get(camera)
        if got is not None and time.time_ns() - got.capture_ns > self.max_age_s * 1e9:
            self._metrics.count(f"stale.{camera}")
            return None
        return got

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        with self._lock:
            caps, self._caps = list(self._caps.values()), {}
        for cap in caps:
            cap.release()

    # ------------------------------------------------------------------ supervision

    def _start_reader(self, cam: str) -> None:
        with self._lock:
            self._generation[cam] += 1
            self._started[cam] = time.time_ns()
            gen = self._generation[cam]
        t = threading.Thread(target=self._read_loop, args=(cam, gen), name=f"opencv-{cam}",
                             daemon=True)
        t.start()
        self._readers[cam] = t
        self._threads = [x for x in self._threads if x.is_alive()] + [t]

    def _watch_loop(self) -> None:
        while not self._stop.wait(self.max_age_s / CHECKS_PER_AGE):
            for cam in self.cameras:
                self._check(cam)

    def _check(self, cam: str) -> None:
        with self._lock:
            if cam in self._ended:
                return
            got = self._latest.get(cam)
            newest = max(got.capture_ns if got else 0, self._started[cam])
        if not self._readers[cam].is_alive():
            why = "died"
        elif time.time_ns() - newest > self.max_age_s * 1e9:
            why = "stalled"
        else:
            return
        now = time.perf_counter()
        if now < self._retry_at[cam]:
            return
        n = self._metrics.count(f"camera_{why}.{cam}")
        log.warning("camera %s: capture %s (no frame for over %.2f s, %d times so far); "
                    "restarting it", cam, why, self.max_age_s, n)
        self._restart(cam, release=why == "died")
        self._retry_at[cam] = time.perf_counter() + self._backoff[cam]
        self._backoff[cam] = min(MAX_BACKOFF_S, 2 * self._backoff[cam])

    def _restart(self, cam: str, release: bool) -> None:
        with self._lock:
            old = self._caps.pop(cam, None)
            self._generation[cam] += 1  # the old reader stops at its next look
        # A stalled reader may sit in read(): releasing under it is unsafe in some backends,
        # so it releases its own capture when read() returns. A dead one holds nothing.
        if old is not None and release:
            old.release()
        try:
            cap = self._open(cam)
        except SourceError as e:
            log.warning("%s; retrying", e)
            return
        with self._lock:
            self._caps[cam] = cap
        self._metrics.count(f"camera_restarts.{cam}")
        self._start_reader(cam)

    def _current(self, cam: str, gen: int) -> bool:
        with self._lock:
            return self._generation[cam] == gen and not self._stop.is_set()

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

    def _read_loop(self, cam: str, gen: int) -> None:
        try:
            self._read(cam, gen)
        except Exception:  # the watchdog sees the thread gone, counts and restarts it
            log.exception("camera %s: capture thread died", cam)

    def _read(self, cam: str, gen: int) -> None:
        with self._lock:
            cap = self._caps.get(cam)
        if cap is not None:
            self._read_frames(cam, gen, cap)

    def _read_frames(self, cam: str, gen: int, cap: Any) -> None:
        is_file = self._is_file(cam)
        fps = cap.get(cv2.CAP_PROP_FPS) if is_file else 0.0
        period = 1.0 / fps if 0 < fps < 1000 else (1.0 / 30 if is_file else 0.0)
        failures, index = 0, 0
        try:
            while self._current(cam, gen):
                t0 = time.perf_counter()
                ok, frame = cap.read()
                if not ok and is_file and self.loop:
                    cap.set(cv2.CAP_PROP_POS_FRAMES, 0)  # replay from the start
                    ok, frame = cap.read()
                if not ok or frame is None:
                    if is_file and not self.loop:
                        log.info("camera %s: video file %s ended; its frames age out", cam,
                                 self.specs[cam])
                        with self._lock:
                            self._ended.add(cam)
                        self._metrics.count(f"camera_ended.{cam}")
                        return
                    failures += 1
                    n = self._metrics.count(f"capture_errors.{cam}")
                    if n <= 3 or n % 100 == 0:
                        log.warning("camera %s: read failed (%d so far)", cam, n)
                    if failures >= REOPEN_AFTER:
                        cap = self._reopen(cam, cap, gen)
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
                    if self._generation[cam] != gen:
                        return  # a restart replaced this reader while it was reading
                    self._latest[cam] = captured
                self._backoff[cam] = MIN_BACKOFF_S  # frames flow again
                self._metrics.count(f"captured.{cam}")
                if period:
                    self._stop.wait(max(0.0, period - (time.perf_counter() - t0)))
        finally:
            if not self._current(cam, gen) and not self._stop.is_set():
                cap.release()  # replaced by a restart: close() no longer knows this capture

    def _reopen(self, cam: str, cap: Any, gen: int) -> Any:
        cap.release()
        try:
            cap = self._open(cam)
        except SourceError as e:
            log.warning("%s; retrying", e)
            return cap  # a released capture: reads fail and we come back here
        with self._lock:
            if self._generation[cam] == gen:
                self._caps[cam] = cap
        self._metrics.count(f"capture_reopened.{cam}")
        return cap
