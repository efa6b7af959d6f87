"""`sparc server --rerun FILE`: what the server decoded and where the bits went, live.

Per camera and observation (timeline ``obs_seq``, shared with the sim's recording):

    server/<cam>/decoded     the decoded frame, as the policy sees it
    server/<cam>/bits        learned codecs: bits the entropy coder spent per latent position
                             (summed over channels, z not included; ``codec.allocation``)
    server/<cam>/mask        learned codecs: fraction of latent channels kept per position
    server/<cam>/bpp         latent_bytes * 8 / (H * W)
    latency/server/decode_ms.<cam>
    latency/server/<stage>   per served observation: assemble_ms, queue_wait_ms, policy_ms,
                             server_ms, capture_to_actions_ms and network_ms.<cam>

The decode thread logs frames and the policy thread logs latency, so every log
call holds one lock (rerun's time is per thread; each call sets its own).
"""

from __future__ import annotations

import logging
import pathlib
import threading
from collections.abc import Mapping

import numpy as np

from codec.allocation import bits_and_mask
from codec.api import StreamDecoder
from sparc_stream.config import ConfigError
from sparc_stream.recording import APPLICATION_ID, heat
from sparc_stream.wire import Frame

log = logging.getLogger(__name__)

SERVED = ("assemble_ms", "queue_wait_ms", "policy_ms", "server_ms", "capture_to_actions_ms")


class ServerRecorder:
    def __init__(self, path: str | pathlib.Path, robot: str) -> None:
        try:
            import rerun as rr  # the viz extra; only when asked for
        except ImportError as e:
            raise ConfigError(f"--rerun {path}: rerun-sdk is not installed "
                              "(pip install 'sparc-stream[viz]')") from e
        self._rr = rr
        self.path = pathlib.Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"{robot}-server")
        self._rec.save(str(self.path))
        self._lock = threading.Lock()

    def decoded(self, cam: str, decoder: StreamDecoder, frame: Frame, image: np.ndarray,
                decode_ms: float) -> None:
        rr = self._rr
        maps = bits_and_mask(decoder, image.shape[:2])
        bpp = 8.0 * frame.latent_bytes / (image.shape[0] * image.shape[1])
        with self._lock:
            self._rec.set_time("obs_seq", sequence=frame.obs_seq)
            self._rec.log(f"server/{cam}/decoded", rr.Image(image))
            self._rec.log(f"server/{cam}/bpp", rr.Scalars([bpp]))
            self._rec.log(f"latency/server/decode_ms.{cam}", rr.Scalars([decode_ms]))
            if maps is not None:
                self._rec.log(f"server/{cam}/bits", rr.Image(heat(maps[0])))
                self._rec.log(f"server/{cam}/mask", rr.Image(heat(maps[1], vmax=1.0)))

    def served(self, obs_seq: int, timings: Mapping[str, float]) -> None:
        names = [n for n in timings if n in SERVED or n.startswith("network_ms.")]
        with self._lock:
            self._rec.set_time("obs_seq", sequence=obs_seq)
            for name in names:
                self._rec.log(f"latency/server/{name}", self._rr.Scalars([timings[name]]))

    def close(self) -> None:
        with self._lock:
            self._rec.flush()
            self._rec.disconnect()
        log.info("rerun recording written to %s", self.path)
