"""Stream encoder/decoder for the learned codecs: ``sparc`` (masked) and ``hyperprior``.

Payload layout (little endian), followed by the z bitstream then the y bitstream::

    u8 version | u8 flags | u16 mask ratio (1e-4 units, 0xFFFF = threshold)
    u16 len(z bytes) | u32 crc32(z bytes + y bytes)

Only the unmasked entries of y are coded; the decoder rebuilds the mask from the
decoded z, its own memory of past hyper-decoder features and the robot state.
Flags: bit 0 masking (SPARC), bit 1 coded with the temporal prior (a model with
one codes every frame after a refresh from the previous frame's decoded z and y).
"""

from __future__ import annotations

import collections
import dataclasses
import struct
import time
import zlib
from collections.abc import Sequence

import numpy as np
import torch

from codec.api import (
    CorruptPayload,
    InputError,
    StateMismatch,
    StreamDecoder,
    StreamEncoder,
    check_image,
    outcome,
)
from codec.models import SIZE_MULTIPLE, hyper_shape
from codec.sparc import CodingState, TemporalContext, masked_y_hat
from codec.zoo import LoadedModel, load
from sparc_stream.types import CAMERAS
from sparc_stream.wire import Frame

PAYLOAD_VERSION = 1
_HEADER = struct.Struct("<BBHHI")
_THRESHOLD = 0xFFFF
_MASKED, _TEMPORAL = 1, 2


def _camera_index(camera: int | str, num_cameras: int) -> int:
    if isinstance(camera, str) and not camera.isdigit():
        if camera not in CAMERAS:
            raise InputError(f"unknown camera {camera!r}; known: {CAMERAS}")
        camera = CAMERAS.index(camera)
    idx = int(camera)
    if not 0 <= idx < num_cameras:
        raise InputError(f"camera index {idx} out of range 0..{num_cameras - 1}")
    return idx


def _ratio_code(mask_ratio: float | None) -> int:
    if mask_ratio is None:
        return _THRESHOLD
    if not 0.0 <= float(mask_ratio) <= 1.0:
        raise InputError(f"mask_ratio must be in [0, 1], got {mask_ratio}")
    return int(round(float(mask_ratio) * 10000))


def analyse(model, images: Sequence[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """The analysis transforms of a batch of checked, same-sized images: y, z (one row per
    image) and each image's share of their wall time. Off the deterministic path: only the
    encoder computes y and z, and it sends their symbols."""
    t0 = time.perf_counter()
    # Contiguous (NCHW): a channels-last view would pick other convolution kernels.
    x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous().float() / 255.0
    with torch.no_grad():
        y = model.backbone.g_a(x)
        t1 = time.perf_counter()
        z = model.backbone.h_a(y)
    t2 = time.perf_counter()
    n = len(images)
    return y, z, {"main_enc_ms": (t1 - t0) * 1e3 / n, "hyper_enc_ms": (t2 - t1) * 1e3 / n,
                  "batch": float(n)}


@dataclasses.dataclass
class _Unsynthesized:
    """A frame decoded up to the synthesis transform (SparcDecoder._entropy_decode)."""

    frame: Frame
    state: CodingState
    symbols: np.ndarray
    z_symbols: np.ndarray
    y_hat: torch.Tensor
    timings: dict


def encode_batch(encoders: Sequence[SparcEncoder], images: Sequence[np.ndarray],
                 state: np.ndarray | None) -> list[Frame | Exception]:
    """One observation's cameras through one batch of the analysis transforms; the
    entropy coding and each stream's state stay per camera. Encoders must share one
    model. A camera whose image is refused gets its error in its place, the rest are
    coded; the frames are those ``encode`` would write (test)."""
    if len({id(e.model) for e in encoders}) > 1:
        raise InputError("batched encoders must share one model")
    out: list[Frame | Exception] = []
    checked: dict[int, np.ndarray] = {}
    for i, image in enumerate(images):
        try:
            checked[i] = check_image(image, SIZE_MULTIPLE)
        except InputError as e:
            out.append(e)
        else:
            out.append(None)
    shapes = {im.shape for im in checked.values()}
    if len(shapes) > 1:  # cameras of different sizes: one batch per size
        for i in checked:
            out[i] = outcome(encoders[i].encode, checked[i], state)
        return out
    if checked:
        got = outcome(analyse, encoders[0].model, list(checked.values()))
        if isinstance(got, Exception):
            for i in checked:
                out[i] = got
            return out
        ys, zs, t = got
        for row, i in enumerate(checked):
            out[i] = outcome(encoders[i]._code, checked[i], state, ys, zs, t, row)
    return out


def decode_batch(decoders: Sequence[SparcDecoder], frames: Sequence[Frame],
                 state: np.ndarray | None) -> list[np.ndarray | Exception]:
    """One observation's frames decoded per camera up to the synthesis transform, then
    synthesized as one batch. A frame that fails gets its error in its place (its stream
    is left as ``decode`` leaves it on that error); the images are those ``decode``
    gives (test)."""
    if len({id(d.model) for d in decoders}) > 1:
        raise InputError("batched decoders must share one model")
    out: list[np.ndarray | Exception] = []
    pending: dict[int, _Unsynthesized] = {}
    for i, (dec, frame) in enumerate(zip(decoders, frames, strict=True)):
        got = outcome(dec._entropy_decode, frame, state)
        out.append(got if isinstance(got, Exception) else None)
        if not isinstance(got, Exception):
            pending[i] = got
    by_shape: dict[tuple, list[int]] = collections.defaultdict(list)
    for i, p in pending.items():
        by_shape[tuple(p.y_hat.shape)].append(i)
    for rows in by_shape.values():
        t0 = time.perf_counter()
        try:
            images = decoders[rows[0]].model.synthesize(
                torch.cat([pending[i].y_hat for i in rows]))
        except Exception as e:  # noqa: BLE001  handed to the caller, per camera
            for i in rows:
                out[i] = e
            continue
        ms = (time.perf_counter() - t0) * 1e3 / len(rows)
        for row, i in enumerate(rows):
            out[i] = decoders[i]._finish(pending[i], images[row], ms)
    return out


class _Memory:
    """The last L hyper-decoder features u of one camera stream (H_t without u_t)."""

    def __init__(self, length: int):
        self.items: collections.deque[torch.Tensor] = collections.deque(maxlen=length)

    def tensor(self) -> torch.Tensor | None:
        if not self.items:
            return None
        return torch.stack(list(self.items), dim=1)

    def push(self, u: torch.Tensor) -> None:
        if not self.items:  # after a refresh the memory starts as copies of u_t
            self.items.extend([u] * (self.items.maxlen - 1))
        self.items.append(u)

    def clear(self) -> None:
        self.items.clear()


class _Learned:
    codec_name = "sparc"

    def __init__(self, model: str | LoadedModel | None = None, camera: int | str = 0,
                 mask_ratio: float | None = None):
        loaded = model if isinstance(model, LoadedModel) else load(model or self.codec_name)
        self.loaded = loaded
        self.model = loaded.model
        self.codec_id = "sparc" if self.model.selector is not None else "hyperprior"
        self.model_id = loaded.model_id
        self.weights_hash = loaded.weights_hash
        self.camera = _camera_index(camera, self.model.cfg.num_cameras)
        self.ratio_code = _ratio_code(mask_ratio)
        self.memory = _Memory(self.model.cfg.history)
        self.context: TemporalContext | None = None  # the previous frame, for the prior

    def _context(self) -> TemporalContext | None:
        return self.context if self.model.temporal is not None else None

    def _keep(self, symbols: np.ndarray, cs: CodingState, z_symbols: np.ndarray) -> None:
        """Remember this frame for the next one's temporal prior (symbols: all of y's)."""
        if self.model.temporal is None:
            return
        mask = torch.from_numpy(cs.mask).to(cs.means.dtype).unsqueeze(0)
        self.context = TemporalContext(masked_y_hat(symbols, cs.means, cs.mask), mask,
                                       torch.from_numpy(z_symbols.astype(np.float32)))

    def _offsets(self, cs: CodingState, keep: np.ndarray) -> np.ndarray | None:
        return None if cs.offsets is None else cs.offsets.reshape(-1)[keep]

    @property
    def mask_ratio(self) -> float | None:
        return None if self.ratio_code == _THRESHOLD else self.ratio_code / 10000


class SparcEncoder(_Learned, StreamEncoder):
    def __init__(self, model=None, camera=0, mask_ratio=None):
        StreamEncoder.__init__(self)
        _Learned.__init__(self, model, camera, mask_ratio)

    def encode(self, image: np.ndarray, state: np.ndarray | None = None) -> Frame:
        image = check_image(image, SIZE_MULTIPLE)
        return self._code(image, state, *analyse(self.model, [image]))

    def _code(self, image: np.ndarray, state: np.ndarray | None, ys: torch.Tensor,
              zs: torch.Tensor, analysis: dict[str, float], index: int = 0) -> Frame:
        """Code one camera's frame from its row ``index`` of the analysis transforms'
        output (a batch of one camera, or of all the cameras of one observation)."""
        seq, refresh = self._next()
        if refresh:
            self.memory.clear()
            self.context = None
        t = dict(analysis)
        y, z = ys[index:index + 1], zs[index:index + 1]
        t2 = time.perf_counter()
        eb = self.model.backbone.entropy_bottleneck
        gc = self.model.backbone.gaussian_conditional
        ctx = self._context()
        if ctx is None:
            z_bytes, z_sym = eb.compress(z)
        else:
            z_sym = eb.symbols(z)
            z_means, z_indexes = self.model.z_coding(ctx)
            z_bytes = gc.compress(z_sym.reshape(-1), z_indexes, z_means)
        z_hat = eb.dequantize(z_sym)
        t3 = time.perf_counter()
        cs = self.model.coding_state(z_hat, self.memory.tensor(), state, self.camera,
                                     self.mask_ratio, timings=t, context=ctx)
        t4 = time.perf_counter()
        keep = cs.mask.reshape(-1)
        # Only the unmasked entries are quantized and coded: the stage's cost follows them.
        y_kept = y.numpy().reshape(-1)[keep]
        mu_kept = cs.means.numpy().reshape(-1)[keep]
        kept_symbols = gc.symbols(y_kept, mu_kept)
        y_bytes = gc.compress(kept_symbols, cs.indexes.reshape(-1)[keep], self._offsets(cs, keep))
        t5 = time.perf_counter()
        self.memory.push(cs.u)
        if self.model.temporal is not None:
            symbols = np.zeros(keep.size, dtype=np.int64)
            symbols[keep] = kept_symbols
            self._keep(symbols, cs, z_sym)
        flags = (_MASKED if self.model.selector is not None else 0) | (
            _TEMPORAL if ctx is not None else 0)
        header = _HEADER.pack(PAYLOAD_VERSION, flags, self.ratio_code, len(z_bytes),
                              zlib.crc32(z_bytes + y_bytes))
        t.update(hyper_entropy_enc_ms=(t3 - t2) * 1e3, entropy_enc_ms=(t5 - t4) * 1e3,
                 coded_symbols=float(keep.sum()), total_symbols=float(keep.size),
                 encode_ms=analysis["main_enc_ms"] + analysis["hyper_enc_ms"]
                 + (t5 - t2) * 1e3)
        # The model id (long: it spells the training lineage) rides on refresh frames, which
        # every stream and every decoder start from; the weights hash, on every frame, is
        # what refuses a mismatched decoder in between.
        return Frame(
            codec=self.codec_id, model=self.model_id if refresh else "",
            weights_hash=self.weights_hash,
            height=image.shape[0], width=image.shape[1], seq=seq, refresh=refresh,
            depends_on=() if refresh else (seq - 1,), state_checksum=cs.checksum,
            payload=header + z_bytes + y_bytes, latent_bytes=len(z_bytes) + len(y_bytes),
            timings=t,
        )


class SparcDecoder(_Learned, StreamDecoder):
    def __init__(self, model=None, camera=0, mask_ratio=None):
        StreamDecoder.__init__(self)
        _Learned.__init__(self, model, camera, mask_ratio)
        self.last_state: CodingState | None = None
        self.last_symbols: np.ndarray | None = None  # (M, h, w) round(y - mu), 0 where masked

    def reset(self) -> None:
        super().reset()
        self.memory.clear()
        self.context = None

    def decode(self, frame: Frame, state: np.ndarray | None = None) -> np.ndarray:
        pending = self._entropy_decode(frame, state)
        t0 = time.perf_counter()
        image = self.model.synthesize(pending.y_hat)[0]
        return self._finish(pending, image, (time.perf_counter() - t0) * 1e3)

    def _entropy_decode(self, frame: Frame, state: np.ndarray | None) -> _Unsynthesized:
        """Everything of a decode up to the synthesis transform: check the frame, decode
        its bits, derive the coding state. The stream's memory is not touched yet."""
        self.check_frame(frame)
        version, flags, ratio_code, z_len, crc = self._header(frame.payload)
        body = frame.payload[_HEADER.size:]
        if zlib.crc32(body) != crc:
            raise CorruptPayload(f"frame {frame.seq}: payload checksum mismatch")
        if frame.height % SIZE_MULTIPLE or frame.width % SIZE_MULTIPLE:
            raise CorruptPayload(f"frame size {frame.height}x{frame.width} is not a multiple of 64")
        if bool(flags & _TEMPORAL) != (self.model.temporal is not None and not frame.refresh):
            raise CorruptPayload(f"frame {frame.seq}: temporal-prior flag does not match the "
                                 f"model and the frame's refresh bit")
        t = {}
        t0 = time.perf_counter()
        if frame.refresh:
            self.memory.clear()
            self.context = None
        ctx = self._context()
        if flags & _TEMPORAL and ctx is None:
            raise StateMismatch(f"frame {frame.seq} needs the previous frame's context")
        eb = self.model.backbone.entropy_bottleneck
        gc = self.model.backbone.gaussian_conditional
        z_shape = (1, *hyper_shape(frame.height, frame.width, self.model.cfg.backbone))
        if ctx is None:
            z_sym = eb.decompress(body[:z_len], z_shape)
        else:
            means, indexes = self.model.z_coding(ctx)
            if means.size != int(np.prod(z_shape)):
                raise CorruptPayload(f"frame {frame.seq}: size differs from the previous frame")
            z_sym = gc.decompress(body[:z_len], indexes, means).reshape(z_shape)
        z_hat = eb.dequantize(z_sym)
        t1 = time.perf_counter()
        ratio = None if ratio_code == _THRESHOLD else ratio_code / 10000
        cs = self.model.coding_state(z_hat, self.memory.tensor(), state, self.camera, ratio,
                                     timings=t, context=ctx)
        if cs.checksum != frame.state_checksum:
            self.reset()
            raise StateMismatch(
                f"frame {frame.seq}: coding-state checksum {cs.checksum:#010x} != "
                f"encoder's {frame.state_checksum:#010x} (memory, robot state or model differ)")
        t2 = time.perf_counter()
        keep = cs.mask.reshape(-1)
        symbols = np.zeros(keep.size, dtype=np.int64)
        symbols[keep] = gc.decompress(body[z_len:], cs.indexes.reshape(-1)[keep],
                                      self._offsets(cs, keep))
        t3 = time.perf_counter()
        t.update(hyper_entropy_dec_ms=(t1 - t0) * 1e3, entropy_dec_ms=(t3 - t2) * 1e3,
                 decode_ms=(t3 - t0) * 1e3)
        y_hat = masked_y_hat(symbols, cs.means, cs.mask)
        return _Unsynthesized(frame, cs, symbols, z_sym, y_hat, t)

    def _finish(self, pending: _Unsynthesized, image: np.ndarray,
                synthesis_ms: float) -> np.ndarray:
        """Commit a decoded frame to the stream's memory once its image exists."""
        cs = pending.state
        self.memory.push(cs.u)
        self._keep(pending.symbols, cs, pending.z_symbols)
        self._last_seq = pending.frame.seq
        self.last_state = cs
        self.last_symbols = pending.symbols.reshape(cs.mask.shape)  # what allocation charges
        t = pending.timings
        t.update(main_dec_ms=synthesis_ms, decode_ms=t["decode_ms"] + synthesis_ms)
        self.last_timings = t
        return image

    def _header(self, payload: bytes):
        if len(payload) < _HEADER.size:
            raise CorruptPayload(f"payload of {len(payload)} bytes is shorter than its header")
        version, flags, ratio_code, z_len, crc = _HEADER.unpack_from(payload)
        if version != PAYLOAD_VERSION:
            raise CorruptPayload(f"payload version {version}, this decoder reads {PAYLOAD_VERSION}")
        if flags & ~(_MASKED | _TEMPORAL):
            raise CorruptPayload(f"payload flags {flags:#04x} carry unknown bits")
        if bool(flags & _MASKED) != (self.model.selector is not None):
            raise CorruptPayload("payload masking flag does not match the model")
        if ratio_code != _THRESHOLD and ratio_code > 10000:
            raise CorruptPayload(f"mask ratio code {ratio_code} out of range")
        if _HEADER.size + z_len > len(payload):
            raise CorruptPayload(f"hyper-latent length {z_len} exceeds the payload")
        return version, flags, ratio_code, z_len, crc


class HyperpriorEncoder(SparcEncoder):
    codec_name = "hyperprior"


class HyperpriorDecoder(SparcDecoder):
    codec_name = "hyperprior"
