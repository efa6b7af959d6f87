"""`sparc relay`: a fault-injecting relay between two Zenoh networks, the edge's and the server's.

    sparc relay --edge-connect tcp/127.0.0.1:7447 tcp/127.0.0.1:7448 \\
        --server-listen tcp/127.0.0.1:7450 --drop 0.05 --reorder 0.05 --seed 1

The relay opens one Zenoh session on each side; nothing else links the two
(multicast and gossip scouting are off on both, so the sides cannot find each
other), so the server must reach the robot and the edge only through it. It
republishes, key expressions and bytes unchanged, with each topic's own QoS:

* edge side -> server side ("up"): ``obs``, ``frame/<camera>``, ``telemetry``;
* server side -> edge side ("down"): ``actions``, ``control``, ``telemetry``;
* liveliness tokens both ways (``alive/<role>``): a token seen on one side is
  declared by the relay on the other while it lives, so the edge still refreshes
  every stream when a server appears and the sim still waits for both daemons.

As Zenoh's own routing does, a message crosses only towards a side where somebody
subscribes to its key: one that nobody on the far side wants is counted
(``up.unsubscribed.telemetry``) and never reaches the link, so the robot's
telemetry costs a constrained uplink nothing unless the server side listens for it.

Messages are not decoded: each direction has a :class:`sparc_stream.faults.Shaper`
that drops, duplicates, reorders, delays and corrupts them at the seeded rates of
``--drop``, ``--duplicate``, ... (``--fault-directions`` picks the directions,
``--kinds`` the topics), and sends them through a link of ``--up-kbit`` /
``--down-kbit`` with a tail-drop queue of ``--queue-bytes`` (a constrained
uplink: a stream that does not fit queues, then loses messages at the bound).
:meth:`Relay.partition` cuts the link both ways until it is called again: every
message is dropped (``up.partitioned.frame``, ...) while liveliness tokens stay, as
in a network outage shorter than Zenoh's lease (tests of a partition use it).
What it did is counted per kind (``up.dropped.frame``, ``up.overflow.frame``,
``up.bytes.frame``, ``down.forwarded.actions``, ...), logged every
``--stats-period-s`` and at exit, and with ``--stats-json`` written to a file as often
(so a run can be watched; the last write is at exit).
"""

from __future__ import annotations

import argparse
import json
import logging
import pathlib
import threading
from dataclasses import dataclass, field

import zenoh

from sparc_stream import keys
from sparc_stream.config import ConfigError, add_dataclass_arguments, dataclass_from_args
from sparc_stream.faults import FaultConfig, RateLimit, Shaper, kind_of
from sparc_stream.runtime import handle_signals
from sparc_stream.session import TOPICS, SessionError, ZenohConfig, open_session
from sparc_stream.telemetry import Metrics

log = logging.getLogger(__name__)

SIDES = ("edge", "server")
DIRECTIONS = {"up": ("edge", "server", ("obs", "frame", "telemetry")),
              "down": ("server", "edge", ("actions", "control", "telemetry"))}
_REMOTE = zenoh.Locality.REMOTE  # never relay what this session itself published


class Relay:
    """Two sessions and the shapers between them; ``with Relay(...) as r:`` runs it.

    ``edge`` and ``server`` are the two sides' Zenoh options; ``faults`` applies to
    the ``directions`` named (``up``, ``down``), ``rates`` (direction -> its link's
    :class:`RateLimit`) to those it names. ``counters()`` says what was done.
    """

    def __init__(self, edge: ZenohConfig, server: ZenohConfig, faults: FaultConfig | None = None,
                 robot: str = "*", directions: tuple[str, ...] = ("up", "down"),
                 rates: dict[str, RateLimit] | None = None) -> None:
        faults = faults or FaultConfig()
        faults.validate()
        rates = dict(rates or {})
        unknown = [d for d in (*directions, *rates) if d not in DIRECTIONS]
        if unknown:
            raise ConfigError(f"directions {unknown} are not of {tuple(DIRECTIONS)}")
        for rate in rates.values():
            rate.validate()
        self._rates = rates
        if robot != "*":
            keys.check_name(robot, "robot")
        self.robot, self.metrics = robot, Metrics("relay")
        self._configs = {"edge": edge, "server": server}
        self._faults = {d: faults if d in directions else FaultConfig() for d in DIRECTIONS}
        self._sessions: dict[str, zenoh.Session] = {}
        self._pubs: dict[tuple[str, str], zenoh.Publisher] = {}
        self._tokens: dict[tuple[str, str], zenoh.LivelinessToken] = {}  # (side, key) -> ours
        self._lock = threading.Lock()
        self._shapers: dict[str, Shaper] = {}
        self._undeclare: list = []
        self._cut = threading.Event()  # set: the link is partitioned, nothing goes through

    def __enter__(self) -> Relay:
        try:
            for side in SIDES:
                self._sessions[side] = open_session(self._configs[side])
            for direction, (src, dst, kinds) in DIRECTIONS.items():
                shaper = Shaper(self._faults[direction], self._emitter(dst), self.metrics,
                                direction, self._rates.get(direction))
                self._shapers[direction] = shaper
                for kind in kinds:
                    self._undeclare.append(self._sessions[src].declare_subscriber(
                        keys.of_kind(self.robot, kind), self._receiver(shaper, direction),
                        allowed_origin=_REMOTE))
            # Tokens last: a daemon that sees the other side's token finds the data path up.
            for src, dst in (("edge", "server"), ("server", "edge")):
                self._undeclare.append(self._sessions[src].liveliness().declare_subscriber(
                    keys.of_kind(self.robot, "alive"), self._mirror(src, dst), history=True))
        except BaseException:
            self.__exit__(None, None, None)
            raise
        log.info("relay up between %s (edge side) and %s (server side), robot %s",
                 _where(self._configs["edge"]), _where(self._configs["server"]), self.robot)
        return self

    def __exit__(self, *exc) -> None:
        for sub in reversed(self._undeclare):
            sub.undeclare()
        self._undeclare.clear()
        for shaper in self._shapers.values():
            shaper.close()
        with self._lock:
            for token in self._tokens.values():
                token.undeclare()
            self._tokens.clear()
            for pub in self._pubs.values():
                pub.undeclare()
            self._pubs.clear()
        for zs in self._sessions.values():
            zs.close()
        self._sessions.clear()

    def counters(self) -> dict[str, int]:
        return self.metrics.counters()

    def partition(self, cut: bool) -> None:
        """Cut the link both ways (``True``), or heal it (``False``)."""
        (self._cut.set if cut else self._cut.clear)()
        self.metrics.count("partitions" if cut else "partitions_healed")
        log.warning("relay: link %s", "cut" if cut else "healed")

    def stats(self) -> dict:
        """The counters, the timing series' percentiles (``up.queue_ms``) and the rates."""
        return {"counters": self.counters(), "timings": self.metrics.summary(),
                "rates": {d: {"kbit": r.kbit, "queue_bytes": r.queue_bytes}
                          for d, r in self._rates.items()}}

    # ------------------------------------------------------------------ data

    def _receiver(self, shaper: Shaper, direction: str):
        dst = DIRECTIONS[direction][1]

        def callback(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            kind = kind_of(key)
            if kind is None:  # our subscriptions only match SPARC keys; a bad name is refused
                self.metrics.reject("relay", "key")
                return
            if self._cut.is_set():
                self.metrics.count(f"{direction}.partitioned.{kind}")
                return
            if not self._publisher(dst, key, kind).matching_status.matching:
                self.metrics.count(f"{direction}.unsubscribed.{kind}")
                return
            shaper.offer(key, kind, sample.payload.to_bytes())
        return callback

    def _publisher(self, side: str, key: str, kind: str) -> zenoh.Publisher:
        """This relay's publisher of ``key`` on ``side`` (declared on first use)."""
        with self._lock:
            pub = self._pubs.get((side, key))
            if pub is None:
                topic = TOPICS[kind]
                pub = self._pubs[(side, key)] = self._sessions[side].declare_publisher(
                    key, congestion_control=topic.congestion_control,
                    priority=topic.priority, express=topic.express,
                    allowed_destination=_REMOTE)
            return pub

    def _emitter(self, side: str):
        def emit(key: str, kind: str, payload: bytes) -> None:
            self._publisher(side, key, kind).put(payload)
        return emit

    # ------------------------------------------------------------------ liveliness

    def _mirror(self, src: str, dst: str):
        def callback(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            with self._lock:
                if (src, key) in self._tokens:
                    return  # the token we declare on this side ourselves
                if sample.kind == zenoh.SampleKind.PUT and (dst, key) not in self._tokens:
                    self._tokens[(dst, key)] = self._sessions[dst].liveliness().declare_token(key)
                    self.metrics.count(f"tokens_mirrored.{dst}")
                elif sample.kind == zenoh.SampleKind.DELETE and (dst, key) in self._tokens:
                    self._tokens.pop((dst, key)).undeclare()
            log.info("liveliness %s %s on the %s side, mirrored to the %s side", key,
                     "up" if sample.kind == zenoh.SampleKind.PUT else "gone", src, dst)
        return callback


def _where(cfg: ZenohConfig) -> str:
    return f"listen={list(cfg.listen)} connect={list(cfg.connect)}"


# ------------------------------------------------------------------ CLI


@dataclass
class RelayConfig:
    robot: str = field(default="*", metadata={"help": "robot whose keys are relayed (* = all)"})
    edge_listen: tuple[str, ...] = field(default=(), metadata={
        "help": "endpoints the edge-side session listens on"})
    edge_connect: tuple[str, ...] = field(default=(), metadata={
        "help": "endpoints the edge-side session connects to (the robot's, the edge's)"})
    server_listen: tuple[str, ...] = field(default=(), metadata={
        "help": "endpoints the server-side session listens on (the server connects here)"})
    server_connect: tuple[str, ...] = field(default=(), metadata={
        "help": "endpoints the server-side session connects to"})
    edge_zenoh_config: pathlib.Path | None = field(default=None, metadata={
        "help": "Zenoh JSON5 file of the edge-side session (TLS, ...); the flags override it"})
    server_zenoh_config: pathlib.Path | None = field(default=None, metadata={
        "help": "Zenoh JSON5 file of the server-side session"})
    fault_directions: tuple[str, ...] = field(default=("up", "down"), metadata={
        "help": "where the faults apply: up (edge -> server: obs, frames), "
                "down (server -> edge and robot: actions, control)",
        "choices": tuple(DIRECTIONS)})
    stats_period_s: float = field(default=10.0, metadata={
        "help": "seconds between log lines of the relay's counters"})
    stats_json: pathlib.Path | None = field(default=None, metadata={
        "help": "write the counters and the queue timings to this JSON file every "
                "--stats-period-s and at exit"})
    up_kbit: float = field(default=0.0, metadata={
        "help": "rate of the edge -> server link in kbit/s (0: unlimited), whatever "
                "--fault-directions says"})
    down_kbit: float = field(default=0.0, metadata={
        "help": "rate of the server -> edge link in kbit/s (0: unlimited)"})
    queue_bytes: int = field(default=RateLimit.queue_bytes, metadata={
        "help": "bytes that may wait for a rate-limited link; a message that does not fit "
                "is dropped (counted as overflow)"})
    faults: FaultConfig = field(default_factory=FaultConfig, metadata={
        "help": "faults injected, seeded"})

    def side(self, name: str) -> ZenohConfig:
        listen, connect = getattr(self, f"{name}_listen"), getattr(self, f"{name}_connect")
        if not listen and not connect:
            raise ConfigError(f"the {name} side needs --{name}-listen or --{name}-connect")
        cfg = ZenohConfig(listen=listen, connect=connect,
                          zenoh_config=getattr(self, f"{name}_zenoh_config"),
                          gossip_scouting=False, multicast_scouting=False)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        if self.robot != "*":
            try:
                keys.check_name(self.robot, "robot")
            except keys.InvalidName as e:
                raise ConfigError(str(e)) from e
        for name in SIDES:
            self.side(name)
        self.faults.validate()
        for rate in self.rates().values():
            rate.validate()
        if not self.stats_period_s > 0:
            raise ConfigError(f"stats_period_s={self.stats_period_s} must be positive")

    def rates(self) -> dict[str, RateLimit]:
        return {d: RateLimit(kbit, self.queue_bytes)
                for d, kbit in (("up", self.up_kbit), ("down", self.down_kbit)) if kbit}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, RelayConfig)


def main(cfg: RelayConfig, stop: threading.Event) -> int:
    cfg.validate()
    relay = Relay(cfg.side("edge"), cfg.side("server"), cfg.faults, cfg.robot,
                  cfg.fault_directions, cfg.rates())
    with relay:
        while not stop.wait(cfg.stats_period_s):
            log.info("relay: %s", json.dumps(relay.counters(), sort_keys=True))
            _write_stats(cfg.stats_json, relay)
    log.info("relay stopped: %s", json.dumps(relay.counters(), sort_keys=True))
    _write_stats(cfg.stats_json, relay)
    return 0


def _write_stats(path: pathlib.Path | None, relay: Relay) -> None:
    """The stats to ``path`` (if any) in one replace: a reader never sees half a file."""
    if path is None:
        return
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(relay.stats(), indent=1, sort_keys=True) + "\n")
    tmp.replace(path)


def run(args) -> int:
    stop = threading.Event()
    with handle_signals(stop):
        try:
            return main(dataclass_from_args(RelayConfig, args), stop)
        except (ConfigError, SessionError, keys.InvalidName) as e:
            log.error("relay: %s", e)
            return 2
