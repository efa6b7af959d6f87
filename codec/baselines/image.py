"""Still-image baselines: raw, PNG, JPEG, WebP and JPEG 2000 (OpenCV), all stateless.

Every frame is a refresh frame that depends on nothing, so a lost frame costs
nothing but itself. The knob (quality, compression, rate) only changes the
encoder: any decoder reads any knob's bitstream.
"""

from __future__ import annotations

import logging
import time

import cv2
import numpy as np

from codec.api import CodecError, CorruptPayload, StreamDecoder, StreamEncoder, check_image
from codec.baselines import headers
from codec.baselines.common import classical_frame, int_option, ms_since
from sparc_stream.wire import Frame

logger = logging.getLogger(__name__)


class _StatelessEncoder(StreamEncoder):
    """Encodes each frame on its own; subclasses turn RGB pixels into bytes."""

    def encode(self, image: np.ndarray, state: np.ndarray | None = None) -> Frame:
        image = check_image(image)
        seq, _ = self._next()
        t0 = time.perf_counter()
        payload = self._to_bytes(image)
        h, w = image.shape[:2]
        return classical_frame(self.codec_id, h, w, seq, True, (), payload,
                               {"encode_ms": ms_since(t0)})

    def _to_bytes(self, rgb: np.ndarray) -> bytes:
        raise NotImplementedError


class _StatelessDecoder(StreamDecoder):
    """Decodes each frame on its own; subclasses turn bytes into RGB pixels."""

    def __init__(self) -> None:
        super().__init__()
        self.last_timings: dict[str, float] = {}

    def decode(self, frame: Frame, state: np.ndarray | None = None) -> np.ndarray:
        self.check_frame(frame)
        t0 = time.perf_counter()
        rgb = self._from_bytes(frame.payload, frame.height, frame.width)
        if rgb.shape != (frame.height, frame.width, 3):
            raise CorruptPayload(f"{self.codec_id}: payload decodes to shape {rgb.shape}, "
                                 f"frame header says {frame.height}x{frame.width}x3")
        self.last_timings = {"decode_ms": ms_since(t0)}
        self._last_seq = frame.seq
        return rgb

    def _from_bytes(self, payload: bytes, height: int, width: int) -> np.ndarray:
        raise NotImplementedError


class RawEncoder(_StatelessEncoder):
    """Uncompressed RGB: the paper's "uncompressed" row, 24 bpp."""

    codec_id = "raw"

    def _to_bytes(self, rgb: np.ndarray) -> bytes:
        return rgb.tobytes()


class RawDecoder(_StatelessDecoder):
    codec_id = "raw"

    def _from_bytes(self, payload: bytes, height: int, width: int) -> np.ndarray:
        if len(payload) != height * width * 3:
            raise CorruptPayload(f"raw: {len(payload)} payload bytes, a {height}x{width} RGB "
                                 f"frame needs {height * width * 3}")
        return np.frombuffer(payload, dtype=np.uint8).reshape(height, width, 3).copy()


class _OpenCVEncoder(_StatelessEncoder):
    """An OpenCV image format; ``_params`` are its ``cv2.imwrite`` flags."""

    ext = ""

    def __init__(self) -> None:
        super().__init__()
        if not cv2.haveImageWriter(self.ext):
            raise CodecError(f"{self.codec_id}: this OpenCV build cannot write {self.ext}")
        self._params: list[int] = []

    def _to_bytes(self, rgb: np.ndarray) -> bytes:
        ok, buf = cv2.imencode(self.ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), self._params)
        if not ok:
            raise CodecError(f"{self.codec_id}: OpenCV failed to encode a {rgb.shape} image")
        return buf.tobytes()


class _OpenCVDecoder(_StatelessDecoder):
    """``header_size`` reads the size the payload declares (``codec.baselines.headers``)."""

    header_size = staticmethod(headers.jpeg_size)

    def _from_bytes(self, payload: bytes, height: int, width: int) -> np.ndarray:
        if not payload:
            raise CorruptPayload(f"{self.codec_id}: empty payload")
        # Before imdecode allocates anything: the bitstream must declare the header's size.
        declared = self.header_size(payload)
        if declared != (height, width):
            raise CorruptPayload(f"{self.codec_id}: payload declares {declared[0]}x{declared[1]}, "
                                 f"frame header says {height}x{width}")
        try:
            # imdecode returns None on truncated or garbage bytes (it logs OpenCV's reason).
            bgr = cv2.imdecode(np.frombuffer(payload, dtype=np.uint8), cv2.IMREAD_COLOR)
        except cv2.error as e:  # OpenCV's own guards (pixel limit, bad tables)
            raise CorruptPayload(f"{self.codec_id}: OpenCV refused the payload: {e}") from e
        if bgr is None:
            raise CorruptPayload(f"{self.codec_id}: {len(payload)} payload bytes do not decode "
                                 "(truncated or not this format)")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class PngEncoder(_OpenCVEncoder):
    """Lossless; ``compression`` (0-9) trades encode time for bytes."""

    codec_id = "png"
    ext = ".png"

    def __init__(self, compression: int = 6) -> None:
        super().__init__()
        self.compression = int_option("png", "compression", compression, 0, 9)
        self._params = [cv2.IMWRITE_PNG_COMPRESSION, self.compression]


class PngDecoder(_OpenCVDecoder):
    codec_id = "png"
    header_size = staticmethod(headers.png_size)


class JpegEncoder(_OpenCVEncoder):
    """Baseline JPEG (4:2:0); ``quality`` 1-100."""

    codec_id = "jpeg"
    ext = ".jpg"

    def __init__(self, quality: int = 75) -> None:
        super().__init__()
        self.quality = int_option("jpeg", "quality", quality, 1, 100)
        self._params = [cv2.IMWRITE_JPEG_QUALITY, self.quality]


class JpegDecoder(_OpenCVDecoder):
    codec_id = "jpeg"
    header_size = staticmethod(headers.jpeg_size)


class WebpEncoder(_OpenCVEncoder):
    """Lossy WebP; ``quality`` 1-100 (libwebp turns >100 into lossless, which we keep out)."""

    codec_id = "webp"
    ext = ".webp"

    def __init__(self, quality: int = 75) -> None:
        super().__init__()
        self.quality = int_option("webp", "quality", quality, 1, 100)
        self._params = [cv2.IMWRITE_WEBP_QUALITY, self.quality]


class WebpDecoder(_OpenCVDecoder):
    codec_id = "webp"
    header_size = staticmethod(headers.webp_size)


class Jp2Encoder(_OpenCVEncoder):
    """JPEG 2000 (OpenJPEG); ``rate_x1000`` is OpenCV's IMWRITE_JPEG2000_COMPRESSION_X1000.

    OpenCV targets a compression ratio of 1000 / rate_x1000 over the 24-bit input,
    so 1000 is (near) lossless and 50 aims at 1.2 bpp.
    """

    codec_id = "jp2"
    ext = ".jp2"

    def __init__(self, rate_x1000: int = 50) -> None:
        super().__init__()
        self.rate_x1000 = int_option("jp2", "rate_x1000", rate_x1000, 1, 1000)
        self._params = [cv2.IMWRITE_JPEG2000_COMPRESSION_X1000, self.rate_x1000]


class Jp2Decoder(_OpenCVDecoder):
    codec_id = "jp2"
    header_size = staticmethod(headers.jp2_size)
