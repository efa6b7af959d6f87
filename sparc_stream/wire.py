"""The versioned msgpack wire format. Never pickle.

Every message is a msgpack map ``{"v": PROTOCOL_VERSION, "t": <type>, ...fields}``.
numpy arrays travel as a msgpack ext (code 1) holding ``[dtype, shape, bytes]``
with a whitelist of dtypes; object dtypes are refused. Decoding checks the
version, the type, every field's presence and type and the size limits, and
raises a :class:`WireError` subclass naming what is wrong.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MAX_ARRAY_BYTES = 32 * 1024 * 1024
MAX_STR = 4096
_NDARRAY_EXT = 1
_DTYPES = {"uint8", "int8", "uint16", "int16", "uint32", "int32", "int64", "float16", "float32",
           "float64", "bool"}


class WireError(ValueError):
    """A message could not be decoded; the text says why."""


class TruncatedMessage(WireError):
    pass


class UnknownVersion(WireError):
    pass


class UnknownMessageType(WireError):
    pass


class FieldError(WireError):
    """A field is missing, of the wrong type, oversized or of the wrong shape."""


def _ext_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.name not in _DTYPES:
            raise TypeError(f"dtype {obj.dtype} cannot go on the wire")
        arr = np.ascontiguousarray(obj)
        body = msgpack.packb([arr.dtype.name, list(arr.shape), arr.tobytes()], use_bin_type=True)
        return msgpack.ExtType(_NDARRAY_EXT, body)
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} cannot go on the wire")


def _ext_hook(code: int, data: bytes) -> Any:
    if code != _NDARRAY_EXT:
        raise FieldError(f"unknown msgpack ext type {code}")
    try:
        dtype, shape, raw = msgpack.unpackb(data, raw=False)
    except (ValueError, msgpack.UnpackException) as e:
        raise FieldError(f"malformed array: {e}") from e
    if dtype not in _DTYPES:
        raise FieldError(f"array dtype {dtype!r} is not allowed")
    if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise FieldError(f"array shape {shape!r} is malformed")
    if len(raw) > MAX_ARRAY_BYTES:
        raise FieldError(f"array of {len(raw)} bytes exceeds {MAX_ARRAY_BYTES}")
    expected = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    if expected != len(raw):
        raise FieldError(f"array of shape {shape} {dtype} needs {expected} bytes, got {len(raw)}")
    return np.frombuffer(raw, dtype=dtype).reshape(shape)


class Message:
    """Base of every wire message: a dataclass with a ``TYPE`` tag."""

    TYPE: ClassVar[str] = ""
    _registry: ClassVar[dict[str, type[Message]]] = {}

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        if cls.TYPE:
            Message._registry[cls.TYPE] = cls

    def to_bytes(self) -> bytes:
        return pack(self)


def pack(msg: Message) -> bytes:
    body = {"v": PROTOCOL_VERSION, "t": msg.TYPE}
    for f in dataclasses.fields(msg):  # type: ignore[arg-type]
        v = getattr(msg, f.name)
        body[f.name] = list(v) if isinstance(v, tuple) else v
    return msgpack.packb(body, default=_ext_default, use_bin_type=True)


def unpack(data: bytes | bytearray | memoryview, expect: type[Message] | None = None) -> Message:
    """Decode one message; ``expect`` pins its type (a frame topic only takes frames)."""
    data = bytes(data)
    if len(data) > MAX_MESSAGE_BYTES:
        raise FieldError(f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    if not data:
        raise TruncatedMessage("empty message")
    try:
        body = msgpack.unpackb(data, raw=False, ext_hook=_ext_hook, strict_map_key=True,
                               max_str_len=MAX_ARRAY_BYTES, max_bin_len=MAX_ARRAY_BYTES)
    except msgpack.OutOfData as e:
        raise TruncatedMessage(f"truncated message ({len(data)} bytes)") from e
    except msgpack.ExtraData as e:
        raise FieldError("trailing bytes after the message") from e
    except (ValueError, msgpack.UnpackException, TypeError) as e:
        if isinstance(e, WireError):
            raise
        raise FieldError(f"not a msgpack message: {e}") from e
    if not isinstance(body, dict):
        raise FieldError(f"message is a {type(body).__name__}, expected a map")
    version = body.pop("v", None)
    if version != PROTOCOL_VERSION:
        raise UnknownVersion(f"protocol version {version!r}, this build speaks {PROTOCOL_VERSION}")
    mtype = body.pop("t", None)
    cls = Message._registry.get(mtype) if isinstance(mtype, str) else None
    if cls is None:
        raise UnknownMessageType(f"unknown message type {mtype!r}")
    if expect is not None and cls is not expect:
        raise UnknownMessageType(f"expected a {expect.TYPE!r} message, got {mtype!r}")
    return _build(cls, body)


def _build(cls: type[Message], body: dict) -> Message:
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name not in body:
            if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
                continue
            raise FieldError(f"{cls.TYPE}: missing field {f.name!r}")
        kwargs[f.name] = _check(cls.TYPE, f.name, hints[f.name], body.pop(f.name))
    if body:
        raise FieldError(f"{cls.TYPE}: unknown fields {sorted(body)}")
    msg = cls(**kwargs)
    check = getattr(msg, "validate", None)
    if check is not None:
        check()
    return msg


def _check(mtype: str, name: str, tp: Any, v: Any) -> Any:
    where = f"{mtype}.{name}"
    origin = typing.get_origin(tp)
    if tp is Any:
        return v
    if tp is bool:
        ok = isinstance(v, bool)
    elif tp is int:
        ok = isinstance(v, int) and not isinstance(v, bool)
    elif tp is float:
        ok = isinstance(v, (int, float)) and not isinstance(v, bool)
        v = float(v) if ok else v
    elif tp is str:
        ok = isinstance(v, str) and len(v) <= MAX_STR
    elif tp is bytes:
        ok = isinstance(v, bytes)
    elif tp is np.ndarray:
        ok = isinstance(v, np.ndarray)
    elif origin is tuple:
        (inner, *_) = typing.get_args(tp)
        ok = isinstance(v, list) and len(v) <= 4096
        if ok:
            v = tuple(_check(mtype, name, inner, x) for x in v)
    elif origin is dict:
        kt, vt = typing.get_args(tp)
        ok = isinstance(v, dict) and len(v) <= 1024
        if ok:
            v = {_check(mtype, name, kt, k): _check(mtype, name, vt, x) for k, x in v.items()}
    else:
        raise TypeError(f"{where}: unsupported annotation {tp}")
    if not ok:
        raise FieldError(f"{where}: expected {getattr(tp, '__name__', tp)}, got {type(v).__name__}")
    return v


@dataclass(frozen=True)
class Frame(Message):
    """One encoded camera frame (edge -> server), also the file format of `sparc compress`."""

    TYPE: ClassVar[str] = "frame"
    codec: str  # stable codec id: "sparc", "hyperprior", "jpeg", "h264", ...
    model: str  # stable model id ("" for classical codecs)
    weights_hash: str  # hex digest of the weights ("" for classical codecs)
    height: int
    width: int
    seq: int
    refresh: bool  # decodes on its own (memory reset / key frame)
    depends_on: tuple[int, ...]  # seqs the decoder state for this frame depends on
    state_checksum: int  # crc32 of the coding state (entropy parameters, mask); 0 if stateless
    payload: bytes  # the codec's bitstream
    latent_bytes: int  # bytes of y + z alone (the paper's bpp figure)
    robot: str = ""
    camera: str = ""
    capture_ns: int = 0
    timings: dict[str, float] = field(default_factory=dict)

    def validate(self) -> None:
        if not (0 < self.height <= 8192 and 0 < self.width <= 8192):
            raise FieldError(f"frame: bad image size {self.height}x{self.width}")
        if self.seq < 0:
            raise FieldError(f"frame: negative seq {self.seq}")
