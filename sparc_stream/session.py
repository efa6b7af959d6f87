"""One way to open a Zenoh session, publish and subscribe SPARC Stream messages.

* :class:`ZenohConfig` holds the common flags of zenoh-python's examples
  (``--mode``, ``--connect``, ``--listen``) plus ``--zenoh-config FILE`` for
  what flags cannot say (TLS certificates, access control, router tuning), and
  ``--tls-dir DIR``, one identity's folder of ``sparc deploy certs``: mutual TLS with
  its certificate and, for a router, the deployment's access control
  (:mod:`sparc_stream.deploy`, docs/DEPLOY.md).
  Multicast scouting is off unless asked for: on a shared network a peer would
  otherwise join whatever SPARC session answers first.
* :data:`TOPICS` is the one table from a topic kind to the message it carries
  and its QoS. Frames, raw frames and observations are dropped under congestion
  (a stale frame is worth less than the next one); actions and control block
  at real-time priority (losing a chunk or a refresh request stalls the robot). The
  actions key also carries the server's :class:`~sparc_stream.wire.ObsDropped` notices.
* Raw frames go through Zenoh shared memory when both ends enable it
  (``zenoh.shm`` is in the 1.10.2 wheel): a sim and an edge on one host then
  pass a pointer instead of copying 49 KB per camera through TCP. Across hosts
  Zenoh copies the buffer into the network message by itself.
"""

from __future__ import annotations

import json
import logging
import pathlib
import random
import re
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from sparc_stream import deploy, keys, wire
from sparc_stream.config import ConfigError, add_dataclass_arguments, dataclass_from_args
from sparc_stream.runtime import unexpected
from sparc_stream.telemetry import Metrics

try:
    import zenoh.shm as zshm
except ModuleNotFoundError:  # a zenoh build without the shared-memory feature
    zshm = None

log = logging.getLogger(__name__)

MODES = ("peer", "client", "router")


class SessionError(RuntimeError):
    """A Zenoh session could not be opened (endpoint in use, no router reachable, ...)."""

_ENDPOINT = re.compile(r"^[a-z][a-z0-9+-]*/\S+$")


@dataclass
class ZenohConfig:
    mode: str | None = field(default=None, metadata={
        "help": "Zenoh mode: peer, client (of a router) or router; unset: the --zenoh-config "
                "file's mode, else peer", "choices": MODES})
    connect: tuple[str, ...] = field(default=(), metadata={
        "help": "endpoints to connect to, e.g. tcp/192.168.1.10:7447 (replace the file's)"})
    listen: tuple[str, ...] = field(default=(), metadata={
        "help": "endpoints to listen on, e.g. tcp/0.0.0.0:7447 (replace the file's)"})
    zenoh_config: pathlib.Path | None = field(default=None, metadata={
        "help": "Zenoh JSON5 config file (TLS, access control, ...); the flags above override it"})
    multicast_scouting: bool = field(default=False, metadata={
        "help": "discover peers by UDP multicast (off unless set, whatever the file says)"})
    gossip_scouting: bool | None = field(default=None, metadata={
        "help": "let peers learn of each other through the peers they know "
                "(unset: the file's value, else Zenoh's default, on)"})
    shared_memory: bool = field(default=True, metadata={
        "help": "use Zenoh shared memory between processes on one host (overrides the file)"})
    scouting_delay_ms: int | None = field(default=None, metadata={
        "help": "in peer mode, how long opening a session waits to discover peers "
                "(unset: the file's value, else Zenoh's default, 500 ms)"})
    tls_dir: pathlib.Path | None = field(default=None, metadata={
        "help": "one identity's folder made by `sparc deploy certs` (ca.pem, cert.pem, "
                "key.pem): mutual TLS with its certificate, a router's also with the "
                "deployment's access control; the mode defaults to router or client"})

    def validate(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ConfigError(f"zenoh mode {self.mode!r} is not one of {MODES}")
        for ep in (*self.connect, *self.listen):
            if not isinstance(ep, str) or not _ENDPOINT.match(ep):
                raise ConfigError(f"zenoh endpoint {ep!r} is not <protocol>/<address>, "
                                  "e.g. tcp/127.0.0.1:7447")
        if self.scouting_delay_ms is not None and self.scouting_delay_ms < 0:
            raise ConfigError(f"scouting_delay_ms={self.scouting_delay_ms} is negative")
        if self.zenoh_config is not None and not pathlib.Path(self.zenoh_config).is_file():
            raise ConfigError(f"zenoh config file {self.zenoh_config} does not exist")
        if self.tls_dir is not None:
            self._check_tls()

    def _check_tls(self) -> None:
        role = deploy.load_identity(self.tls_dir).role
        if self.mode is not None and (self.mode == "router") != (role == "router"):
            raise ConfigError(f"tls_dir {self.tls_dir} holds {role} credentials, which "
                              f"do not go with mode {self.mode}")
        if role == "router":
            plain = [ep for ep in self.listen if not ep.startswith("tls/")]
            if plain:
                raise ConfigError(f"a router with tls_dir listens on tls/ endpoints only "
                                  f"(its access control names certificates), not {plain}")

    def default_mode(self) -> str:
        """The mode when neither the flags nor a file set one."""
        if self.tls_dir is None:
            return "peer"
        return "router" if deploy.load_identity(self.tls_dir).role == "router" else "client"

    def overrides(self) -> dict[str, Any]:
        """The Zenoh config keys these options set, as JSON-able values."""
        out: dict[str, Any] = {"scouting/multicast/enabled": self.multicast_scouting,
                               "transport/shared_memory/enabled": self.shared_memory}
        if self.mode is not None or self.zenoh_config is None:
            out["mode"] = self.mode or self.default_mode()
        if self.connect or self.zenoh_config is None:
            out["connect/endpoints"] = list(self.connect)
        if self.listen or self.zenoh_config is None:
            out["listen/endpoints"] = list(self.listen)
        if self.gossip_scouting is not None:
            out["scouting/gossip/enabled"] = self.gossip_scouting
        if self.scouting_delay_ms is not None:
            out["scouting/delay"] = self.scouting_delay_ms
        return out


def add_arguments(parser) -> None:
    """Add the Zenoh flags alone (a daemon config nests ZenohConfig instead)."""
    add_dataclass_arguments(parser, ZenohConfig, config_flag=False)


def config_from_args(args) -> ZenohConfig:
    return dataclass_from_args(ZenohConfig, args)


def _ephemeral_ports() -> tuple[int, int]:
    """The range the kernel draws outgoing connections' source ports from."""
    try:
        lo, hi = pathlib.Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()
        return int(lo), int(hi)
    except (OSError, ValueError):
        return 32768, 60999  # Linux's default


def loopback(port: int | None = None, host: str = "127.0.0.1") -> str:
    """A tcp endpoint on ``host`` (an address of this host, 127.0.0.1 by default); without
    ``port``, one that is free now and lies below the ephemeral range. A port the OS hands
    out as free (bind to 0) comes from that range, so before the listener binds it an
    outgoing connection of another session can take it as its source port ("address
    already in use", seen with many sessions)."""
    if port is None:
        lo = _ephemeral_ports()[0]
        rng = random.Random()
        for _ in range(200):
            candidate = rng.randrange(10000, max(10001, lo))
            with socket.socket() as s:
                try:
                    s.bind((host, candidate))
                except OSError:
                    continue
            port = candidate
            break
        else:  # every draw taken: fall back to what the OS picks
            with socket.socket() as s:
                s.bind((host, 0))
                port = s.getsockname()[1]
    return f"tcp/{host}:{port}"


# The transmit-queue settings of deploy/zenoh/peer.json5 (tests keep the two equal), the
# default when no config file is given: with Zenoh's own (2 batches, 1 ms before a drop)
# a loaded CPU drops one camera's frame out of a burst of three.
TRANSPORT = {"link": {"tx": {"queue": {
    "size": {"control": 2, "real_time": 4, "interactive_high": 8, "interactive_low": 4,
             "data_high": 8, "data": 4, "data_low": 4, "background": 2},
    "congestion_control": {"drop": {"wait_before_drop": 20000}}}}},
    "shared_memory": {"enabled": True}}


def build_config(cfg: ZenohConfig) -> zenoh.Config:
    cfg.validate()
    try:
        zcfg = (zenoh.Config.from_file(str(cfg.zenoh_config)) if cfg.zenoh_config is not None
                else zenoh.Config.from_json5(json.dumps({"transport": TRANSPORT})))
        profile = deploy.zenoh_overrides(cfg.tls_dir) if cfg.tls_dir is not None else {}
        for key, value in (profile | cfg.overrides()).items():
            zcfg.insert_json5(key, json.dumps(value))
    except zenoh.ZError as e:
        raise ConfigError(f"bad zenoh configuration: {e}") from e
    return zcfg


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    """Open a session; hold it in ``with`` (a callback subscriber without close() hangs exit)."""
    zcfg = build_config(cfg)
    where = (f"mode={zcfg.get_json('mode')} connect={list(cfg.connect)} "
             f"listen={list(cfg.listen)} config={cfg.zenoh_config}")
    log.info("opening zenoh session: %s", where)
    try:
        return zenoh.open(zcfg)
    except zenoh.ZError as e:
        raise SessionError(f"cannot open a zenoh session ({where}): {e}") from e


# ------------------------------------------------------------------ topics


@dataclass(frozen=True)
class Topic:
    messages: tuple[type[wire.Message], ...]  # what may travel on it; anything else is refused
    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority
    express: bool  # send at once instead of batching with other messages


_CC, _P = zenoh.CongestionControl, zenoh.Priority
TOPICS: dict[str, Topic] = {
    "raw": Topic((wire.RawFrame,), _CC.DROP, _P.DATA_HIGH, express=True),
    "obs": Topic((wire.Obs,), _CC.DROP, _P.INTERACTIVE_HIGH, express=True),
    "frame": Topic((wire.Frame,), _CC.DROP, _P.INTERACTIVE_HIGH, express=True),
    "actions": Topic((wire.Actions, wire.ObsDropped), _CC.BLOCK, _P.REAL_TIME, express=True),
    "control": Topic((wire.Control,), _CC.BLOCK, _P.REAL_TIME, express=True),
    "telemetry": Topic((wire.Telemetry,), _CC.DROP, _P.DATA_LOW, express=False),
}


class KeyMismatch(wire.WireError):
    """A message names another robot or camera than the key it arrived on."""

    reason = "key"


class MessagePublisher:
    """Packs messages and puts them on one key with that topic's QoS; counts what it sends."""

    def __init__(self, session: zenoh.Session, key: str, metrics: Metrics | None = None,
                 shm_bytes: int = 0) -> None:
        self.key = key
        self.kind = keys.parse(key).kind
        self.topic = TOPICS[self.kind]
        self._metrics = metrics
        self._pool = _ShmPool.create(shm_bytes, self.kind, metrics) if shm_bytes > 0 else None
        self._pub = session.declare_publisher(
            key, congestion_control=self.topic.congestion_control,
            priority=self.topic.priority, express=self.topic.express)

    def put(self, msg: wire.Message) -> int:
        """Send one message; return its size on the wire."""
        if not isinstance(msg, self.topic.messages):
            raise TypeError(f"{self.key} carries "
                            f"{' or '.join(m.__name__ for m in self.topic.messages)}, "
                            f"not {type(msg).__name__}")
        data = msg.to_bytes()
        self._pub.put(self._pool.wrap(data) if self._pool is not None else data)
        if self._metrics is not None:
            self._metrics.sent(self.kind, len(data))
        return len(data)

    def matching(self) -> bool:
        """Whether some subscriber on the network matches this key now."""
        # zenoh 1.10.2 returns a MatchingStatus object here (always truthy), though its
        # stub says bool: read the flag, whichever it is.
        status = self._pub.matching_status
        return bool(getattr(status, "matching", status))

    def close(self) -> None:
        self._pub.undeclare()

    def __enter__(self) -> MessagePublisher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def raw_publisher(session: zenoh.Session, robot: str, camera: str, metrics: Metrics | None,
                  frame_bytes: int, use_shm: bool = True, depth: int = 8) -> MessagePublisher:
    """A raw-frame publisher with a shared-memory pool of ``depth`` frames."""
    shm = depth * (frame_bytes + 512) if use_shm else 0
    return MessagePublisher(session, keys.raw(robot, camera), metrics, shm_bytes=shm)


class _ShmPool:
    MIN_BYTES = 4096  # zenoh's allocator refuses smaller pools

    def __init__(self, provider: Any, kind: str, metrics: Metrics | None) -> None:
        self._provider = provider
        self._kind = kind
        self._metrics = metrics

    @classmethod
    def create(cls, size: int, kind: str, metrics: Metrics | None) -> _ShmPool | None:
        """A pool of ``size`` bytes, or None (copies) where shared memory is unavailable."""
        if zshm is None:
            log.warning("this zenoh build has no shared memory; %s frames go by copy", kind)
            return None
        try:
            provider = zshm.ShmProvider.default_backend(max(size, cls.MIN_BYTES))
        except zenoh.ZError as e:  # e.g. no /dev/shm in a container
            log.warning("no shared-memory pool of %d bytes (%s); %s frames go by copy",
                        size, e, kind)
            return None
        return cls(provider, kind, metrics)

    def wrap(self, data: bytes) -> zenoh.ZBytes | bytes:
        try:
            buf = self._provider.alloc(len(data), zshm.GarbageCollect())
        except zenoh.ZError as e:
            # The pool is full while receivers still hold earlier frames: send a plain
            # copy rather than drop the frame or block the sim.
            if self._metrics is not None:
                self._metrics.count(f"shm_fallback.{self._kind}")
            log.debug("shared-memory pool full (%s); sending %d bytes by copy", e, len(data))
            return data
        buf[:] = data
        return zenoh.ZBytes(buf)


# ------------------------------------------------------------------ receiving


def decode_sample(key: str, data: bytes, metrics: Metrics) -> tuple[wire.Message, keys.Key] | None:
    """Decode a payload that arrived on ``key``; reject it (log + count) if it is bad."""
    try:
        parsed = keys.parse(key)
        topic = TOPICS.get(parsed.kind)
    except (keys.InvalidKey, keys.InvalidName) as e:
        _reject(metrics, "unknown", "key", key, str(e))
        return None
    if topic is None:
        _reject(metrics, parsed.kind, "key", key, f"no messages travel on {parsed.kind!r} keys")
        return None
    try:
        msg = wire.unpack(data, expect=topic.messages)
        _check_key(msg, parsed)
    except wire.WireError as e:
        _reject(metrics, parsed.kind, e.reason, key, str(e))
        return None
    metrics.received(parsed.kind, len(data))
    return msg, parsed


def _check_key(msg: wire.Message, key: keys.Key) -> None:
    robot = getattr(msg, "robot", "")
    if robot and robot != key.robot:
        raise KeyMismatch(f"message for robot {robot!r} on robot {key.robot!r}'s key")
    camera = getattr(msg, "camera", "")
    if key.camera and camera and camera != key.camera:
        raise KeyMismatch(f"frame of camera {camera!r} on camera {key.camera!r}'s key")


def _reject(metrics: Metrics, topic: str, reason: str, key: str, why: str) -> None:
    n = metrics.reject(topic, reason)
    # Log the first few of each kind, then one in a thousand: a flood of garbage
    # must not turn into a flood of log lines.
    if n <= 10 or n % 1000 == 0:
        log.warning("rejected message on %s (%s, %d so far): %s", key, reason, n, why)


def subscribe(session: zenoh.Session, key_expr: str,
              on_message: Callable[[wire.Message, keys.Key], None],
              metrics: Metrics) -> zenoh.Subscriber:
    """Subscribe with decoding: ``on_message(msg, key)`` gets only valid messages.

    The callback runs on a Zenoh thread; bad payloads are rejected and counted
    (``rejected.<topic>.<reason>``) and the subscriber keeps serving.
    """

    def callback(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        got = decode_sample(key, sample.payload.to_bytes(), metrics)
        if got is not None:
            guarded(metrics, got[1].kind, key, on_message, *got)

    return session.declare_subscriber(key_expr, callback)


def guarded(metrics: Metrics, kind: str, key: str, handler: Callable[..., None],
            *args: Any) -> None:
    """Run a message handler on a Zenoh thread; an error it did not expect drops the message.

    Counted as ``errors.callback_<kind>.<reason>`` and logged with the key; the
    subscriber keeps serving.
    """
    try:
        handler(*args)
    except Exception as e:  # noqa: BLE001  the message boundary: logged, counted, dropped
        unexpected(metrics, f"callback_{kind}", f"message on {key}", e)


# ------------------------------------------------------------------ liveliness


def declare_alive(session: zenoh.Session, robot: str, role: str) -> zenoh.LivelinessToken:
    """A token on ``sparc/<robot>/alive/<role>``, alive until undeclare() or the session ends."""
    return session.liveliness().declare_token(keys.liveliness(robot, role))


def watch_alive(session: zenoh.Session, key_expr: str,
                on_change: Callable[[keys.Key, bool], None],
                history: bool = True) -> zenoh.Subscriber:
    """Call ``on_change(key, alive)`` when a matching token appears or goes away."""

    def callback(sample: zenoh.Sample) -> None:
        try:
            key = keys.parse(str(sample.key_expr))
        except (keys.InvalidKey, keys.InvalidName) as e:
            log.warning("ignoring liveliness token %s: %s", sample.key_expr, e)
            return
        on_change(key, sample.kind == zenoh.SampleKind.PUT)

    return session.liveliness().declare_subscriber(key_expr, callback, history=history)


def alive_now(session: zenoh.Session, key_expr: str, timeout: float = 1.0) -> list[keys.Key]:
    """The tokens matching ``key_expr`` alive now (a liveliness query)."""
    found = []
    for reply in session.liveliness().get(key_expr, timeout=timeout):
        if reply.ok is not None:
            found.append(keys.parse(str(reply.ok.key_expr)))
    return sorted(found)

