"""The demo's own Zenoh peer: what it hears of the sim, edge and server.

Always: the last telemetry of every process, the camera list of the first
observation and the codec header of the first frame. With ``capture=True``
(``sparc demo --rerun``) also every observation, raw frame, encoded frame and
action chunk, so the recording can be written once the run is over without
loading the daemons while they are measured.
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from sparc_stream import keys, session, wire
from sparc_stream.telemetry import Metrics

log = logging.getLogger(__name__)

MAX_CAPTURED = 20_000  # messages of each kind kept for the recording, at most


class Observer:
    def __init__(self, zs, robot: str, capture: bool = False) -> None:
        self.capture = capture
        self.metrics = Metrics(f"demo:{robot}")
        self.cameras: tuple[str, ...] = ()
        self.obs: dict[int, wire.Obs] = {}
        self.raw: dict[tuple[int, str], np.ndarray] = {}
        self.frames: list[wire.Frame] = []
        self.actions: list[wire.Actions] = []
        self._telemetry: dict[str, wire.Telemetry] = {}
        self._header: dict[str, str] = {}
        self._lock = threading.Lock()
        m = self.metrics
        self._subs = [session.subscribe(zs, keys.telemetry(robot), self._on_telemetry, m),
                      session.subscribe(zs, keys.obs(robot), self._on_obs, m),
                      session.subscribe(zs, keys.all_frames(robot), self._on_frame, m)]
        if capture:
            self._subs += [session.subscribe(zs, keys.all_raw(robot), self._on_raw, m),
                           session.subscribe(zs, keys.actions(robot), self._on_actions, m)]

    def _on_telemetry(self, msg: wire.Telemetry, key: keys.Key) -> None:
        with self._lock:
            self._telemetry[msg.source] = msg

    def _on_obs(self, msg: wire.Obs, key: keys.Key) -> None:
        with self._lock:
            if not self.cameras:
                self.cameras = msg.cameras
            if self.capture and len(self.obs) < MAX_CAPTURED:
                self.obs[msg.seq] = msg

    def _on_frame(self, msg: wire.Frame, key: keys.Key) -> None:
        with self._lock:
            if not self._header:
                self._header = {"codec": msg.codec, "model": msg.model,
                                "weights_hash": msg.weights_hash}
            if self.capture and len(self.frames) < MAX_CAPTURED:
                self.frames.append(msg)

    def _on_raw(self, msg: wire.RawFrame, key: keys.Key) -> None:
        with self._lock:
            if len(self.raw) < MAX_CAPTURED:
                self.raw[(msg.seq, msg.camera)] = msg.image

    def _on_actions(self, msg: wire.Actions | wire.ObsDropped, key: keys.Key) -> None:
        if not isinstance(msg, wire.Actions):
            return  # a server's drop notice: no chunk to record
        with self._lock:
            if len(self.actions) < MAX_CAPTURED:
                self.actions.append(msg)

    def codec_info(self) -> dict[str, str]:
        with self._lock:
            return dict(self._header)

    def telemetry(self) -> dict[str, dict]:
        """source -> its last counters and timing percentiles."""
        with self._lock:
            return {src: {"counters": t.counters, "timings": t.timings, "ts": t.ts}
                    for src, t in sorted(self._telemetry.items())}

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()
