"""Every Zenoh key expression SPARC Stream uses, in one place (docs/ARCHITECTURE.md's table).

    sparc/<robot>/raw/<camera>      robot -> edge, same host (raw frames, shared memory)
    sparc/<robot>/obs               robot -> edge and server (seq, state, instruction)
    sparc/<robot>/frame/<camera>    edge -> server (encoded frames)
    sparc/<robot>/actions           server -> robot (action chunks, drop notices)
    sparc/<robot>/control           server -> edge (refresh requests)
    sparc/<robot>/telemetry         all (counters and timings)
    sparc/<robot>/alive/<role>      liveliness tokens (sim, edge, server)

Robot, camera and role names are single key chunks: a ``/`` would shift the
chunks, and ``* $ ? #`` are Zenoh's wildcard and selector characters, so a name
holding one would subscribe to (or publish on) other robots' topics.
"""

from __future__ import annotations

from typing import NamedTuple

PREFIX = "sparc"
# Kinds of topic, the second-to-last or last chunk of a key; session.py maps each to its QoS.
KINDS: tuple[str, ...] = ("raw", "obs", "frame", "actions", "control", "telemetry", "alive")
_PER_CAMERA = frozenset({"raw", "frame"})
_FORBIDDEN = frozenset("/*$?#")
MAX_NAME = 128


class InvalidName(ValueError):
    """A robot, camera or role name cannot be a key-expression chunk."""


class InvalidKey(ValueError):
    """A key expression is not one of SPARC Stream's."""


def check_name(name: object, what: str = "name") -> str:
    """Return ``name`` if it is a usable key chunk, else raise :class:`InvalidName`."""
    if not isinstance(name, str) or not name:
        raise InvalidName(f"{what} must be a non-empty string, got {name!r}")
    if len(name) > MAX_NAME:
        raise InvalidName(f"{what} {name[:32]!r}... is longer than {MAX_NAME} characters")
    bad = sorted({c for c in name if c in _FORBIDDEN or c.isspace() or not c.isprintable()})
    if bad:
        raise InvalidName(f"{what} {name!r} holds forbidden characters {bad} "
                          "(no / * $ ? # or white space)")
    return name


def _key(robot: str, *chunks: str) -> str:
    return "/".join((PREFIX, check_name(robot, "robot"), *chunks))


def raw(robot: str, camera: str) -> str:
    return _key(robot, "raw", check_name(camera, "camera"))


def obs(robot: str) -> str:
    return _key(robot, "obs")


def frame(robot: str, camera: str) -> str:
    return _key(robot, "frame", check_name(camera, "camera"))


def actions(robot: str) -> str:
    return _key(robot, "actions")


def control(robot: str) -> str:
    return _key(robot, "control")


def telemetry(robot: str) -> str:
    return _key(robot, "telemetry")


def liveliness(robot: str, role: str) -> str:
    return _key(robot, "alive", check_name(role, "role"))


# Wildcard helpers for subscribers. ``robot="*"`` means every robot.
def _robot_or_any(robot: str) -> str:
    return "*" if robot == "*" else check_name(robot, "robot")


def all_raw(robot: str) -> str:
    return f"{PREFIX}/{_robot_or_any(robot)}/raw/*"


def all_frames(robot: str) -> str:
    return f"{PREFIX}/{_robot_or_any(robot)}/frame/*"


def all_liveliness(robot: str = "*") -> str:
    return f"{PREFIX}/{_robot_or_any(robot)}/alive/*"


def all_telemetry() -> str:
    return f"{PREFIX}/*/telemetry"


def of_kind(robot: str, kind: str) -> str:
    """Every key of one kind for ``robot`` (``"*"``: every robot), e.g. ``sparc/*/frame/*``."""
    if kind not in KINDS:
        raise InvalidKey(f"{kind!r} is not one of the kinds {KINDS}")
    tail = "/*" if kind in _PER_CAMERA or kind == "alive" else ""
    return f"{PREFIX}/{_robot_or_any(robot)}/{kind}{tail}"


def robot_all(robot: str = "*") -> str:
    """Everything about one robot (how servers scale out by key expression)."""
    return f"{PREFIX}/{_robot_or_any(robot)}/**"


class Key(NamedTuple):
    robot: str
    kind: str
    camera: str  # the camera of raw/frame keys, the role of alive keys, "" otherwise


def parse(key: str) -> Key:
    """Split a concrete key (as a sample carries it) into robot, kind and camera/role."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != PREFIX or parts[2] not in KINDS:
        raise InvalidKey(f"{key!r} is not a {PREFIX}/<robot>/<kind>[/<name>] key")
    robot, kind, rest = parts[1], parts[2], parts[3:]
    check_name(robot, "robot")
    needs_name = kind in _PER_CAMERA or kind == "alive"
    if len(rest) != (1 if needs_name else 0):
        raise InvalidKey(f"{key!r}: a {kind!r} key has {'one' if needs_name else 'no'} "
                         "chunk after the kind")
    name = check_name(rest[0], "camera" if kind != "alive" else "role") if rest else ""
    return Key(robot, kind, name)
