"""The versioned msgpack wire format. Never pickle.

Every message is a msgpack map ``{"v": PROTOCOL_VERSION, "t": <type>, ...fields}``
whose fields are those of a frozen dataclass below, in declaration order.
numpy arrays travel as a msgpack ext (code 1) holding ``[dtype, shape, bytes]``,
little-endian, with a whitelist of dtypes; object dtypes are refused.

A message is checked when it is built, on either end: field types and size
limits (from the annotations), then the message's own ``validate()`` (shapes,
ranges, names). Decoding also checks the version, the type and the set of
fields, and every failure raises a :class:`WireError` subclass whose
``reason`` is a short tag for telemetry counters. Decoded arrays are read-only
views of the received bytes.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np

from sparc_stream import keys
from sparc_stream.types import ACTION_DIM

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MAX_ARRAY_BYTES = 32 * 1024 * 1024
MAX_STR = 4096  # characters in one string field
MAX_ITEMS = 4096  # entries in one list or map field
MAX_IMAGE_SIDE = 8192
MAX_CHUNK = 1024  # actions in one chunk
MAX_STATE = 1024  # entries of the robot state
_NDARRAY_EXT = 1
_DTYPES = frozenset({"uint8", "int8", "uint16", "int16", "uint32", "int32", "int64", "float16",
                     "float32", "float64", "bool"})
_INT_MIN, _INT_END = -(2**63), 2**64  # what a msgpack int can hold


class WireError(ValueError):
    """A message could not be decoded or built; the text says why."""

    reason: ClassVar[str] = "malformed"


class MalformedMessage(WireError):
    """Not a msgpack map, trailing bytes, or a malformed array."""


class TruncatedMessage(WireError):
    reason = "truncated"


class Oversized(WireError):
    """The message, or one of its fields, is over its size limit."""

    reason = "oversized"


class UnknownVersion(WireError):
    reason = "version"


class UnknownMessageType(WireError):
    reason = "type"


class WrongMessageType(WireError):
    """A valid message of another type than the topic carries."""

    reason = "wrong_type"


class FieldError(WireError):
    """A field is missing, unknown, of the wrong type or out of range."""

    reason = "field"


class ShapeError(FieldError):
    """An array has the wrong dtype or shape."""

    reason = "shape"


# ---------------------------------------------------------------- arrays


def _pack_array(obj: Any) -> msgpack.ExtType:
    if not isinstance(obj, np.ndarray):
        raise TypeError(f"{type(obj).__name__} cannot go on the wire")
    arr = np.ascontiguousarray(obj, dtype=obj.dtype.newbyteorder("<"))
    body = msgpack.packb([arr.dtype.name, list(arr.shape), arr.tobytes()], use_bin_type=True)
    return msgpack.ExtType(_NDARRAY_EXT, body)


def _unpack_array(code: int, data: bytes) -> np.ndarray:
    if code != _NDARRAY_EXT:
        raise MalformedMessage(f"unknown msgpack ext type {code}")
    try:
        dtype, shape, raw = msgpack.unpackb(data, raw=False, use_list=True)
    except (ValueError, TypeError) as e:  # msgpack's errors are ValueErrors; TypeError: not 3
        raise MalformedMessage(f"malformed array: {e}") from e
    if not isinstance(dtype, str) or dtype not in _DTYPES:
        raise ShapeError(f"array dtype {dtype!r} is not allowed on the wire")
    # No side may exceed the byte limit: numpy refuses a shape whose sides multiply past
    # its own size limit (ValueError) even when another side is 0 and the array is empty.
    if not (isinstance(shape, list) and len(shape) <= 8
            and all(type(s) is int and 0 <= s <= MAX_ARRAY_BYTES for s in shape)):
        raise ShapeError(f"array shape {shape!r} is malformed")
    if not isinstance(raw, bytes):
        raise MalformedMessage(f"array data is a {type(raw).__name__}, not bytes")
    if len(raw) > MAX_ARRAY_BYTES:
        raise Oversized(f"array of {len(raw)} bytes exceeds {MAX_ARRAY_BYTES}")
    dt = np.dtype(dtype).newbyteorder("<")
    expected = math.prod(shape) * dt.itemsize  # Python ints: a crafted shape cannot overflow
    if expected != len(raw):
        raise ShapeError(f"array of shape {shape} {dtype} needs {expected} bytes, got {len(raw)}")
    arr = np.frombuffer(raw, dtype=dt).reshape(shape)
    if dtype == "bool" and raw and np.frombuffer(raw, np.uint8).max() > 1:
        raise ShapeError("bool array holds bytes other than 0 and 1")
    return arr.astype(arr.dtype.newbyteorder("="), copy=False)


# ---------------------------------------------------------------- field checks


def _check(where: str, tp: Any, v: Any) -> Any:
    """Check ``v`` against annotation ``tp``; return it normalised (tuples, Python scalars)."""
    origin = typing.get_origin(tp)
    if tp is bool:
        ok = isinstance(v, (bool, np.bool_))
        v = bool(v) if ok else v
    elif tp is int:
        ok = isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))
        if ok:
            v = int(v)
            if not _INT_MIN <= v < _INT_END:
                raise Oversized(f"{where}: integer {v} does not fit in 64 bits")
    elif tp is float:
        ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
        v = float(v) if ok else v
        if ok and not math.isfinite(v):
            # No field carries NaN or infinity; one would poison every statistic it enters
            # (and NaN != NaN: a message holding one is not even equal to itself).
            raise FieldError(f"{where}: {v} is not a finite number")
    elif tp is str:
        ok = isinstance(v, str)
        if ok and len(v) > MAX_STR:
            raise Oversized(f"{where}: string of {len(v)} characters exceeds {MAX_STR}")
    elif tp is bytes:
        ok = isinstance(v, (bytes, bytearray, memoryview))
        v = bytes(v) if ok else v
        if ok and len(v) > MAX_ARRAY_BYTES:
            raise Oversized(f"{where}: {len(v)} bytes exceed {MAX_ARRAY_BYTES}")
    elif tp is np.ndarray:
        ok = isinstance(v, np.ndarray)
        if ok and v.dtype.name not in _DTYPES:
            raise ShapeError(f"{where}: dtype {v.dtype} cannot go on the wire")
        if ok and v.nbytes > MAX_ARRAY_BYTES:
            raise Oversized(f"{where}: array of {v.nbytes} bytes exceeds {MAX_ARRAY_BYTES}")
    elif origin is tuple:
        ok = isinstance(v, (list, tuple))
        if ok:
            _check_len(where, v)
            inner = typing.get_args(tp)[0]
            v = tuple(_check(where, inner, x) for x in v)
    elif origin is dict:
        ok = isinstance(v, dict)
        if ok:
            _check_len(where, v)
            kt, vt = typing.get_args(tp)
            v = {_check(where, kt, k): _check(where, vt, x) for k, x in v.items()}
    else:
        raise TypeError(f"{where}: unsupported annotation {tp}")
    if not ok:
        raise FieldError(f"{where}: expected {_name(tp)}, got {type(v).__name__}")
    return v


def _check_len(where: str, v: Any) -> None:
    if len(v) > MAX_ITEMS:
        raise Oversized(f"{where}: {len(v)} entries exceed {MAX_ITEMS}")


def _name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp)


def _array(where: str, a: np.ndarray, dtype: str, ndim: int) -> None:
    if a.dtype.name != dtype or a.ndim != ndim:
        raise ShapeError(f"{where}: expected a {ndim}-D {dtype} array, got {a.ndim}-D {a.dtype}")


def _positive(where: str, v: int, limit: int) -> None:
    if not 0 < v <= limit:
        raise FieldError(f"{where}: {v} is not in 1..{limit}")


def _non_negative(where: str, v: int) -> None:
    if v < 0:
        raise FieldError(f"{where}: {v} is negative")


def _finite(where: str, a: np.ndarray) -> None:
    if not np.isfinite(a).all():
        raise FieldError(f"{where}: holds NaN or infinite values")


def _name_field(where: str, name: str, allow_empty: bool = False) -> None:
    if allow_empty and name == "":
        return
    try:
        keys.check_name(name, where)
    except keys.InvalidName as e:
        raise FieldError(str(e)) from e


# ---------------------------------------------------------------- messages


@functools.cache
def _fields(cls: type) -> tuple[tuple[str, Any, bool], ...]:
    """(name, annotation, required) for each field of a message class."""
    hints = typing.get_type_hints(cls)
    return tuple(
        (f.name, hints[f.name],
         f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
        for f in dataclasses.fields(cls)
    )


class Message:
    """Base of every wire message: a frozen dataclass with a ``TYPE`` tag."""

    TYPE: ClassVar[str] = ""
    _registry: ClassVar[dict[str, type[Message]]] = {}

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        if cls.TYPE:
            if cls.TYPE in Message._registry:
                raise TypeError(f"message type {cls.TYPE!r} is defined twice")
            Message._registry[cls.TYPE] = cls

    def __post_init__(self) -> None:
        for name, tp, _ in _fields(type(self)):
            object.__setattr__(self, name, _check(f"{self.TYPE}.{name}", tp, getattr(self, name)))
        self.validate()

    def validate(self) -> None:
        """Value checks beyond the annotations; raise a :class:`FieldError`."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_same(getattr(self, n), getattr(other, n)) for n, _, _ in _fields(type(self)))

    __hash__ = None  # type: ignore[assignment]  # arrays and dicts make messages unhashable

    def to_bytes(self) -> bytes:
        return pack(self)

    @classmethod
    def from_bytes(cls, data: bytes | bytearray | memoryview) -> typing.Self:
        return unpack(data, expect=cls)  # type: ignore[return-value]


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                and np.array_equal(a, b))
    return a == b


def pack(msg: Message) -> bytes:
    body = {"v": PROTOCOL_VERSION, "t": msg.TYPE}
    body.update((name, getattr(msg, name)) for name, _, _ in _fields(type(msg)))
    data = msgpack.packb(body, default=_pack_array, use_bin_type=True)
    if len(data) > MAX_MESSAGE_BYTES:
        raise Oversized(f"{msg.TYPE} message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    return data


def _decode(data: bytes) -> Any:
    # A streaming Unpacker with fixed limits tells "incomplete" (OutOfData) apart from
    # "over a limit" (ValueError); unpackb derives its limits from len(data) and blurs the two.
    # Arrays stay raw ExtTypes until the version and type are known (_build decodes them), so
    # a message of another protocol version is reported as such, not as a malformed array.
    u = msgpack.Unpacker(raw=False, ext_hook=msgpack.ExtType, strict_map_key=True,
                         max_buffer_size=MAX_MESSAGE_BYTES, max_str_len=4 * MAX_STR,
                         max_bin_len=MAX_ARRAY_BYTES, max_array_len=MAX_ITEMS,
                         max_map_len=MAX_ITEMS, max_ext_len=MAX_ARRAY_BYTES + 1024)
    u.feed(data)
    try:
        body = u.unpack()
    except msgpack.OutOfData as e:
        raise TruncatedMessage(f"truncated message ({len(data)} bytes)") from e
    except ValueError as e:  # msgpack's FormatError, StackError and limit errors
        if "exceeds max_" in str(e):
            raise Oversized(f"field over its size limit: {e}") from e
        raise MalformedMessage(f"not a msgpack message: {e}") from e
    if u.tell() != len(data):
        raise MalformedMessage(f"{len(data) - u.tell()} trailing bytes after the message")
    return body


def unpack(data: bytes | bytearray | memoryview,
           expect: type[Message] | tuple[type[Message], ...] | None = None) -> Message:
    """Decode one message; ``expect`` pins its type, or types (a frame topic only takes
    frames; the actions topic takes chunks and drop notices)."""
    data = bytes(data)
    if len(data) > MAX_MESSAGE_BYTES:
        raise Oversized(f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    if not data:
        raise TruncatedMessage("empty message")
    body = _decode(data)
    if not isinstance(body, dict):
        raise MalformedMessage(f"message is a {type(body).__name__}, expected a map")
    version = body.pop("v", None)
    if version != PROTOCOL_VERSION or type(version) is not int:
        raise UnknownVersion(f"protocol version {version!r}, this build speaks {PROTOCOL_VERSION}")
    mtype = body.pop("t", None)
    cls = Message._registry.get(mtype) if isinstance(mtype, str) else None
    if cls is None:
        raise UnknownMessageType(f"unknown message type {mtype!r}")
    allowed = expect if isinstance(expect, tuple) else (expect,)
    if expect is not None and cls not in allowed:
        names = " or ".join(repr(c.TYPE) for c in allowed)
        raise WrongMessageType(f"expected a {names} message, got {mtype!r}")
    return _build(cls, body)


def _build(cls: type[Message], body: dict) -> Message:
    names = {name for name, _, _ in _fields(cls)}
    unknown = sorted(repr(k) for k in body if k not in names)
    if unknown:
        raise FieldError(f"{cls.TYPE}: unknown fields {', '.join(unknown)}")
    missing = [name for name, _, required in _fields(cls) if required and name not in body]
    if missing:
        raise FieldError(f"{cls.TYPE}: missing fields {missing}")
    for name, tp, _ in _fields(cls):
        v = body.get(name)
        if tp is np.ndarray and isinstance(v, msgpack.ExtType):
            body[name] = _unpack_array(v.code, v.data)
    return cls(**body)


@dataclass(frozen=True, eq=False)
class Frame(Message):
    """One encoded camera frame (edge -> server), also the file format of `sparc compress`."""

    TYPE: ClassVar[str] = "frame"
    codec: str  # stable codec id: "sparc", "hyperprior", "jpeg", "h264", ...
    model: str  # stable model id ("" for classical codecs; learned ones: refresh frames only)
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
    # The observation (Obs.seq) whose camera frame this is; -1 outside a robot stream
    # (`sparc compress`). ``seq`` stays the codec stream's own number, used by depends_on.
    obs_seq: int = -1

    def validate(self) -> None:
        if not (0 < self.height <= MAX_IMAGE_SIDE and 0 < self.width <= MAX_IMAGE_SIDE):
            raise FieldError(f"frame: bad image size {self.height}x{self.width}")
        _non_negative("frame.seq", self.seq)
        _non_negative("frame.latent_bytes", self.latent_bytes)
        _non_negative("frame.capture_ns", self.capture_ns)
        if self.obs_seq < -1:
            raise FieldError(f"frame.obs_seq {self.obs_seq} is below -1")
        if any(not 0 <= d < self.seq for d in self.depends_on):
            raise FieldError(f"frame {self.seq}: depends_on {self.depends_on} holds a seq that "
                             "is not an earlier frame")
        _name_field("frame.robot", self.robot, allow_empty=True)
        _name_field("frame.camera", self.camera, allow_empty=True)


@dataclass(frozen=True, eq=False)
class Obs(Message):
    """One observation request (robot -> edge and server): everything but the images."""

    TYPE: ClassVar[str] = "obs"
    seq: int
    capture_ns: int
    robot: str
    task: str
    instruction: str
    state: np.ndarray  # (state_dim,) float32, robomimic STATE_KEYS order
    cameras: tuple[str, ...]  # the cameras whose frames complete this observation
    height: int
    width: int
    # (d, ACTION_DIM) float32: the actions the robot executes from this observation's step
    # on before the answer can arrive (real-time chunking); none in lockstep. Added after
    # the first golden bytes: an obs without it decodes with no committed actions.
    committed: np.ndarray = field(default_factory=lambda: _no_actions())

    def validate(self) -> None:
        _non_negative("obs.seq", self.seq)
        _non_negative("obs.capture_ns", self.capture_ns)
        _name_field("obs.robot", self.robot)
        _array("obs.state", self.state, "float32", 1)
        _positive("obs.state length", self.state.shape[0], MAX_STATE)
        _finite("obs.state", self.state)
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise FieldError(f"obs.cameras must be non-empty and unique, got {self.cameras}")
        for cam in self.cameras:
            _name_field("obs.cameras", cam)
        _positive("obs.height", self.height, MAX_IMAGE_SIDE)
        _positive("obs.width", self.width, MAX_IMAGE_SIDE)
        _action_rows("obs.committed", self.committed, 0)


def _no_actions() -> np.ndarray:
    return np.zeros((0, ACTION_DIM), np.float32)


def _action_rows(where: str, a: np.ndarray, least: int) -> None:
    """A (n, ACTION_DIM) float32 array of finite actions, least <= n <= MAX_CHUNK."""
    _array(where, a, "float32", 2)
    if a.shape[1] != ACTION_DIM:
        raise ShapeError(f"{where}: expected {ACTION_DIM} columns, got {a.shape[1]}")
    if not least <= a.shape[0] <= MAX_CHUNK:
        raise FieldError(f"{where}: {a.shape[0]} actions is not in {least}..{MAX_CHUNK}")
    _finite(where, a)  # a NaN must never reach a robot


@dataclass(frozen=True, eq=False)
class RawFrame(Message):
    """One uncompressed camera frame (robot -> edge on the same host)."""

    TYPE: ClassVar[str] = "raw"
    robot: str
    camera: str
    seq: int
    capture_ns: int
    image: np.ndarray  # HxWx3 uint8

    def validate(self) -> None:
        _name_field("raw.robot", self.robot)
        _name_field("raw.camera", self.camera)
        _non_negative("raw.seq", self.seq)
        _non_negative("raw.capture_ns", self.capture_ns)
        _array("raw.image", self.image, "uint8", 3)
        h, w, c = self.image.shape
        if c != 3:
            raise ShapeError(f"raw.image: expected HxWx3, got shape {self.image.shape}")
        _positive("raw.image height", h, MAX_IMAGE_SIDE)
        _positive("raw.image width", w, MAX_IMAGE_SIDE)


@dataclass(frozen=True, eq=False)
class Actions(Message):
    """An action chunk (server -> robot) answering observation ``obs_seq``."""

    TYPE: ClassVar[str] = "actions"
    robot: str
    obs_seq: int
    actions: np.ndarray  # (chunk, ACTION_DIM) float32
    timings: dict[str, float]  # server stages, ms
    server_id: str
    # The most committed actions the server's policy conditions on (its manifest's
    # max_delay; 0: none, so the robot sends none). Added after the first golden bytes.
    max_committed: int = 0

    def validate(self) -> None:
        _name_field("actions.robot", self.robot)
        _non_negative("actions.obs_seq", self.obs_seq)
        _action_rows("actions.actions", self.actions, 1)
        _non_negative("actions.max_committed", self.max_committed)


# Why a server gave up on an observation (ObsDropped.reason), one tag per way it can.
DROP_REASONS: tuple[str, ...] = (
    "decode_failed",  # a frame of it did not decode (gap, state mismatch, corrupt, error)
    "awaiting_refresh",  # a camera's stream is broken until its next refresh frame
    "stale",  # its frames waited longer than the server's max age for the decoder
    "stale_camera",  # a frame of it was captured too long before it (a frozen camera)
    "model_mismatch",  # a frame of another codec, model or weights
    "frames_overdue",  # its frames did not all arrive in time (lost on the way)
    "obs_lost",  # its frames arrived, its obs message did not
    "incomplete",  # a later observation completed first: this one never can
    "timeout",  # nothing more arrived for it within the server's max age
    "evicted",  # too many observations open at once
    "superseded",  # a newer observation replaced it before the policy started on it
    "refused",  # the obs message was refused on arrival (cameras, state, size)
    "policy_error",  # the policy gave no actions for it
)


@dataclass(frozen=True, eq=False)
class ObsDropped(Message):
    """The server gave up on observation ``obs_seq`` (server -> robot, on the actions key).

    Sent at most once per observation, instead of an answer that will never come: the
    robot observes again at once rather than waiting out its timeout. Added after the
    first golden bytes: a robot that predates it rejects it as an unknown type.
    """

    TYPE: ClassVar[str] = "dropped"
    robot: str
    obs_seq: int
    reason: str
    server_id: str

    def validate(self) -> None:
        _name_field("dropped.robot", self.robot)
        _non_negative("dropped.obs_seq", self.obs_seq)
        if self.reason not in DROP_REASONS:
            raise FieldError(f"dropped.reason {self.reason!r} is not one of {DROP_REASONS}")


CONTROL_KINDS: tuple[str, ...] = ("refresh",)


@dataclass(frozen=True, eq=False)
class Control(Message):
    """A request to the edge: ``refresh`` makes the next frame decode on its own."""

    TYPE: ClassVar[str] = "control"
    robot: str
    camera: str  # "" for every camera
    kind: str
    reason: str
    last_good_seq: int  # the last frame seq decoded on that stream, -1 for none

    def validate(self) -> None:
        _name_field("control.robot", self.robot)
        _name_field("control.camera", self.camera, allow_empty=True)
        if self.kind not in CONTROL_KINDS:
            raise FieldError(f"control.kind {self.kind!r} is not one of {CONTROL_KINDS}")
        if self.last_good_seq < -1:
            raise FieldError(f"control.last_good_seq {self.last_good_seq} is below -1")


@dataclass(frozen=True, eq=False)
class Telemetry(Message):
    """Counters and timing summaries of one process, published periodically."""

    TYPE: ClassVar[str] = "telemetry"
    source: str  # e.g. "edge:robot0"
    counters: dict[str, int]
    timings: dict[str, float]  # "<stage>_ms.p50", "<stage>_ms.p95", ...
    ts: float  # wall-clock seconds since the epoch

    def validate(self) -> None:
        negative = sorted(k for k, v in self.counters.items() if v < 0)
        if negative:
            raise FieldError(f"telemetry: negative counters {negative}")
