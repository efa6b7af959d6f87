"""The stream interface every codec sits behind, learned or classical.

A camera stream is stateful on both ends (feature memory, video GOP): one
:class:`StreamEncoder` per camera on the edge, one :class:`StreamDecoder` per
camera on the server. Frames travel as :class:`sparc_stream.wire.Frame`.

Decoders never decode against the wrong state: a frame whose ``depends_on``
is not what the decoder last decoded raises :class:`StreamGap`, a checksum
mismatch raises :class:`StateMismatch`, a model mismatch :class:`ModelMismatch`;
the caller asks the encoder for a refresh and drops the frame.
"""

from __future__ import annotations

import abc

import numpy as np

from sparc_stream.wire import Frame


class CodecError(ValueError):
    """Base of every codec error; the text says what was wrong."""


class InputError(CodecError):
    """The image handed to an encoder has the wrong dtype, shape or size."""


class UnknownCodec(CodecError):
    """No codec of that name is registered."""


class ModelMismatch(CodecError):
    """A frame was written by another codec, model or weights than this decoder's."""


class StateMismatch(CodecError):
    """The decoder's coding state differs from the encoder's (checksum mismatch)."""


class StreamGap(CodecError):
    """A frame depends on a frame this decoder has not decoded; a refresh is needed."""


class CorruptPayload(CodecError):
    """The bitstream could not be decoded (truncated or garbage bytes)."""


def outcome(fn, *args):
    """``fn(*args)``, or the exception it raised: the batch calls of one observation's
    cameras (``codec.streams.encode_cameras``) hand each camera's error to the caller,
    whose message boundary logs and counts it, instead of losing the other cameras."""
    try:
        return fn(*args)
    except Exception as e:  # noqa: BLE001  returned, and handled by the caller
        return e


def check_image(image: np.ndarray, multiple: int = 1) -> np.ndarray:
    """Validate an HxWx3 uint8 image; ``multiple`` is the size granularity the codec needs."""
    if not isinstance(image, np.ndarray):
        raise InputError(f"expected a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise InputError(f"expected uint8 pixels, got dtype {image.dtype}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise InputError(f"expected an HxWx3 RGB image, got shape {image.shape}")
    h, w = image.shape[:2]
    if h == 0 or w == 0 or h % multiple or w % multiple:
        raise InputError(f"image size {h}x{w} is not a positive multiple of {multiple}")
    return np.ascontiguousarray(image)


class StreamEncoder(abc.ABC):
    codec_id: str = ""
    model_id: str = ""
    weights_hash: str = ""

    def __init__(self) -> None:
        self._seq = 0
        self._refresh = True

    @abc.abstractmethod
    def encode(self, image: np.ndarray, state: np.ndarray | None = None) -> Frame:
        """Encode one HxWx3 uint8 frame; ``state`` is the robot state (SPARC's FiLM input)."""

    def request_refresh(self) -> None:
        """Make the next frame decodable on its own (memory reset / key frame)."""
        self._refresh = True

    def _next(self) -> tuple[int, bool]:
        seq, refresh = self._seq, self._refresh
        self._seq += 1
        self._refresh = False
        return seq, refresh


class StreamDecoder(abc.ABC):
    codec_id: str = ""
    model_id: str = ""
    weights_hash: str = ""

    def __init__(self) -> None:
        self._last_seq: int | None = None

    @abc.abstractmethod
    def decode(self, frame: Frame, state: np.ndarray | None = None) -> np.ndarray:
        """Decode one frame to HxWx3 uint8, or raise a :class:`CodecError`."""

    def reset(self) -> None:
        self._last_seq = None

    def check_frame(self, frame: Frame) -> None:
        """Refuse frames of another codec/model and frames whose state we do not hold."""
        # A frame that depends on an earlier one may leave the model id out (the refresh
        # frame that started its stream named it); its weights hash is always checked.
        model = frame.model if frame.model or frame.refresh else self.model_id
        if (frame.codec, model, frame.weights_hash) != (
            self.codec_id, self.model_id, self.weights_hash
        ):
            raise ModelMismatch(
                f"frame from codec={frame.codec!r} model={frame.model!r} "
                f"weights={frame.weights_hash[:12]!r}, decoder is codec={self.codec_id!r} "
                f"model={self.model_id!r} weights={self.weights_hash[:12]!r}"
            )
        if frame.refresh:
            return
        if self._last_seq is None or tuple(frame.depends_on) != (self._last_seq,):
            raise StreamGap(
                f"frame {frame.seq} depends on {tuple(frame.depends_on)}, "
                f"decoder last decoded {self._last_seq}"
            )
