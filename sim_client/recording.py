"""What the sim writes to a rerun recording: camera frames, executed actions, latency.

Entities live under ``sim/``; the timelines are ``obs_seq`` (shared with the
server's recording, so a merged file lines frames up with their decoded
versions) and ``step`` (control steps over the whole run).
"""

from __future__ import annotations

import logging
import pathlib

import numpy as np

from sparc_stream.recording import APPLICATION_ID

log = logging.getLogger(__name__)


class SimRecorder:
    def __init__(self, path: str | pathlib.Path, robot: str) -> None:
        import rerun as rr  # optional dependency (the viz extra); only when asked for

        self._rr = rr
        path = pathlib.Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"{robot}-sim")
        self._rec.save(str(path))
        self.path = path

    def frames(self, seq: int, step: int, images: dict[str, np.ndarray]) -> None:
        self._time(seq=seq, step=step)
        for cam, image in images.items():
            self._rec.log(f"sim/camera/{cam}", self._rr.Image(image))

    def action(self, step: int, action: np.ndarray, stalled: bool, queue_len: int) -> None:
        self._rec.set_time("step", sequence=step)
        self._rec.log("sim/action", self._rr.Scalars(np.asarray(action, np.float64)))
        self._rec.log("sim/stall", self._rr.Scalars([float(stalled)]))
        self._rec.log("sim/queue_len", self._rr.Scalars([float(queue_len)]))

    def answer(self, seq: int, step: int, roundtrip_ms: float, e2e_ms: float,
               chunk: np.ndarray) -> None:
        self._time(seq=seq, step=step)
        self._rec.log("latency/roundtrip_ms", self._rr.Scalars([roundtrip_ms]))
        self._rec.log("latency/e2e_ms", self._rr.Scalars([e2e_ms]))
        self._rec.log("sim/chunk", self._rr.Tensor(np.asarray(chunk, np.float32),
                                                   dim_names=("step", "dim")))

    def episode(self, step: int, index: int, seed: int, success: bool) -> None:
        self._rec.set_time("step", sequence=step)
        self._rec.log("sim/episode", self._rr.TextLog(
            f"episode {index} seed {seed}: {'success' if success else 'failure'}"))

    def _time(self, seq: int, step: int) -> None:
        self._rec.set_time("obs_seq", sequence=seq)
        self._rec.set_time("step", sequence=step)

    def close(self) -> None:
        self._rec.flush()
        self._rec.disconnect()
        log.info("rerun recording written to %s", self.path)
