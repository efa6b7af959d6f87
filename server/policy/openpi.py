"""A remote openpi policy behind the Policy interface: ``sparc server --policy openpi:HOST:PORT``.

Each decoded observation goes to an openpi-compatible websocket policy server
(openpi's ``WebsocketPolicyServer``: pi0, pi0.5, or anything speaking its protocol)
and its action chunk comes back. The protocol: connect, receive the server's
metadata, then per observation send one msgpack map and receive one (a text
frame instead is the server's error). numpy arrays are maps
``{b"__ndarray__": True, b"data", b"dtype", b"shape"}``, openpi's msgpack-numpy.

This is our own small client, not the ``openpi-client`` package: that package pins
``numpy<2`` (it works with numpy 2, but pip cannot install it beside torch and
MuJoCo without ``--no-deps``), and its decoder builds arrays of whatever dtype
the remote names, object arrays included. Here a reply holds plain numeric arrays
only, of the size its shape says, or it is refused; nothing is ever unpickled.

Which observation keys the remote reads is a :class:`KeyMap` (YAML file given with
``--policy-options key_map=FILE``; ``deploy/openpi/keys.yaml`` documents it). At
start-up one probe observation (black frames, zero state) checks that the remote
answers ``(chunk, ACTION_DIM)`` actions; anything else is refused with the shape.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import logging
import pathlib
import time
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np
import yaml

from server.policy.base import Policy, PolicyError
from sparc_stream.config import ConfigError
from sparc_stream.types import ACTION_DIM, STATE_DIM, ActionChunk, Observation

log = logging.getLogger(__name__)

MODEL_ID = "openpi-remote/1"
MAX_REPLY_BYTES = 64 * 2**20
MAX_CHUNK = 1024
_KINDS = frozenset("biuf")  # bool, signed, unsigned, float: never object, void or complex


class OpenpiError(PolicyError):
    """The remote policy could not be reached, or answered something we cannot use."""


@dataclass(frozen=True)
class KeyMap:
    """Where each part of an observation goes in the remote's observation dict."""

    images: dict[str, str] = field(default_factory=lambda: {
        "agentview": "observation/image", "robot0_eye_in_hand": "observation/wrist_image",
        "sideview": "observation/side_image"})
    state: str = "observation/state"  # the STATE_DIM float32 robot state
    prompt: str = "prompt"  # the language instruction
    actions: str = "actions"  # the reply's (chunk, ACTION_DIM) action array
    image_size: int = 128  # side of the probe frames sent at start-up

    @classmethod
    def from_yaml(cls, path: str | pathlib.Path) -> KeyMap:
        try:
            data = yaml.safe_load(pathlib.Path(path).read_text()) or {}
        except (OSError, yaml.YAMLError) as e:
            raise ConfigError(f"openpi key map {path}: {e}") from e
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names) if isinstance(data, dict) else ["<not a map>"]
        if unknown:
            raise ConfigError(f"openpi key map {path}: unknown keys {unknown}; "
                              f"known {sorted(names)}")
        km = cls(**data)
        if not isinstance(km.images, dict) or not km.images:
            raise ConfigError(f"openpi key map {path}: images must map cameras to keys")
        return km


# ---------------------------------------------------------------- msgpack-numpy, strict


def _pack(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in _KINDS:
            raise OpenpiError(f"cannot send an array of dtype {obj.dtype}")
        arr = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str,
                b"shape": list(arr.shape)}
    raise TypeError(f"{type(obj).__name__} cannot go to the remote policy")


def _unpack(obj: dict) -> Any:
    if b"__ndarray__" not in obj and b"__npgeneric__" not in obj:
        return obj
    try:
        dtype = np.dtype(obj[b"dtype"])
    except (KeyError, TypeError) as e:
        raise OpenpiError(f"reply holds a malformed array: {e}") from e
    if dtype.kind not in _KINDS:
        raise OpenpiError(f"reply holds an array of dtype {dtype}; only numeric dtypes are read")
    if b"__npgeneric__" in obj:
        return dtype.type(obj.get(b"data"))
    shape, data = obj.get(b"shape"), obj.get(b"data")
    if not (isinstance(shape, list | tuple) and all(type(s) is int and s >= 0 for s in shape)
            and isinstance(data, bytes) and len(data) == int(np.prod(shape)) * dtype.itemsize):
        raise OpenpiError(f"reply holds a malformed array (shape {shape!r}, dtype {dtype})")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def unpack_reply(data: bytes | str) -> dict:
    if isinstance(data, str):  # openpi's server sends its traceback as text
        raise OpenpiError(f"remote policy error: {data.strip().splitlines()[-1][:500]}")
    try:
        reply = msgpack.unpackb(data, object_hook=_unpack, strict_map_key=False)
    except (ValueError, TypeError, msgpack.ExtraData) as e:
        raise OpenpiError(f"reply is not msgpack-numpy: {e}") from e
    if not isinstance(reply, dict):
        raise OpenpiError(f"reply is a {type(reply).__name__}, not a map")
    return reply


# ---------------------------------------------------------------- the policy


class OpenpiPolicy(Policy):
    def __init__(self, host: str, port: int, key_map: KeyMap | None = None,
                 timeout_s: float = 30.0) -> None:
        self.uri, self.keys, self.timeout_s = f"ws://{host}:{port}", key_map or KeyMap(), timeout_s
        self._ws, self._stack = None, contextlib.ExitStack()
        self.metadata = self._connect()
        probe = self._infer_actions(self._probe())
        self._chunk = probe.shape[0]
        log.info("openpi policy at %s: chunks of %d x %d actions, metadata %s", self.uri,
                 *probe.shape, sorted(self.metadata))

    @classmethod
    def from_spec(cls, spec: str, options: dict[str, Any]) -> OpenpiPolicy:
        """``openpi:HOST:PORT`` plus the policy options ``key_map`` (a YAML file), ``timeout_s``."""
        _, _, where = spec.partition(":")
        host, _, port = where.rpartition(":")
        if not host or not port.isdigit():
            raise ConfigError(f"policy={spec!r}: expected openpi:HOST:PORT")
        unknown = sorted(set(options) - {"key_map", "timeout_s"})
        if unknown:
            raise ConfigError(f"policy option(s) {unknown} unknown; openpi takes key_map, "
                              "timeout_s")
        km = KeyMap.from_yaml(options["key_map"]) if "key_map" in options else KeyMap()
        return cls(host, int(port), km, float(options.get("timeout_s", 30.0)))

    def _connect(self) -> dict:
        import websockets.sync.client  # the openpi extra; only for a remote policy

        self.close()
        try:
            # Entered as a context manager (websockets >= 17.1 warns otherwise); close() exits.
            self._ws = self._stack.enter_context(websockets.sync.client.connect(
                self.uri, compression=None, max_size=MAX_REPLY_BYTES,
                open_timeout=self.timeout_s))
            return unpack_reply(self._ws.recv(timeout=self.timeout_s))
        except (OSError, TimeoutError, websockets.exceptions.WebSocketException) as e:
            self.close()
            raise OpenpiError(f"cannot reach the openpi policy at {self.uri}: {e}") from e

    def _probe(self) -> dict:
        side = self.keys.image_size
        images = {cam: np.zeros((side, side, 3), np.uint8) for cam in self.keys.images}
        return self._request(Observation(images=images, state=np.zeros(STATE_DIM, np.float32),
                                         instruction=""))

    def _request(self, observation: Observation) -> dict:
        missing = [c for c in self.keys.images if c not in observation.images]
        if missing:
            raise OpenpiError(f"observation lacks cameras {missing} that the key map sends")
        request = {key: np.asarray(observation.images[cam]) for cam, key in
                   self.keys.images.items()}
        request[self.keys.state] = np.asarray(observation.state, np.float32)
        request[self.keys.prompt] = observation.instruction
        return request

    def _infer_actions(self, request: dict) -> np.ndarray:
        import websockets

        if self._ws is None:
            self.metadata = self._connect()  # the last call lost the connection
        try:
            self._ws.send(msgpack.packb(request, default=_pack))
            reply = unpack_reply(self._ws.recv(timeout=self.timeout_s))
        except (OSError, TimeoutError, websockets.exceptions.WebSocketException) as e:
            self.close()
            raise OpenpiError(f"openpi policy at {self.uri}: {e}") from e
        self.last_reply = reply
        actions = reply.get(self.keys.actions)
        if not isinstance(actions, np.ndarray) or actions.ndim != 2:
            got = getattr(actions, "shape", type(actions).__name__)
            raise OpenpiError(f"reply key {self.keys.actions!r} is {got}, expected a (chunk, "
                              f"{ACTION_DIM}) array; reply keys {sorted(reply)}")
        chunk, dim = actions.shape
        if dim != ACTION_DIM or not 0 < chunk <= MAX_CHUNK:
            raise OpenpiError(f"the remote policy answers actions of shape {actions.shape}; this "
                              f"robot takes chunks of 1..{MAX_CHUNK} x {ACTION_DIM} actions")
        if not np.all(np.isfinite(actions)):
            raise OpenpiError("the remote policy answered non-finite actions")
        return actions.astype(np.float32)

    # -- Policy ------------------------------------------------------------------
    @property
    def model_id(self) -> str:
        return MODEL_ID

    @property
    def weights_hash(self) -> str:
        """Of the remote's metadata: what it says about itself is all we can know."""
        return hashlib.sha256(msgpack.packb(self.metadata, default=_pack)).hexdigest()

    @property
    def chunk_size(self) -> int:
        return self._chunk

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.keys.images)

    @property
    def image_size(self) -> int:
        return self.keys.image_size

    def infer(self, observation: Observation) -> ActionChunk:
        t0 = time.perf_counter()
        actions = self._infer_actions(self._request(observation))
        timings = {"infer_ms": (time.perf_counter() - t0) * 1e3}
        remote = self.last_reply.get("server_timing", {})
        if isinstance(remote, dict) and isinstance(remote.get("infer_ms"), float):
            timings["remote_infer_ms"] = remote["infer_ms"]
        return ActionChunk(actions=actions, obs_seq=observation.seq, timings=timings)

    def action_loss(self, batch) -> Any:
        raise PolicyError("a remote openpi policy has no differentiable action loss here")

    def close(self) -> None:
        self._ws = None
        self._stack.close()

