"""Typed configuration: dataclasses with help text beside each field, turned into
argparse options and loadable from a YAML/TOML file that the CLI then overrides.

    @dataclass
    class EdgeConfig:
        robot: str = field(default="robot0", metadata={"help": "robot name in key expressions"})
        zenoh: ZenohConfig = field(default_factory=ZenohConfig)   # nested: flat flags

    add_dataclass_arguments(parser, EdgeConfig)
    cfg = dataclass_from_args(EdgeConfig, args)          # --config FILE, then flags

Supported field types: bool, int, float, str, pathlib.Path, ``X | None``,
``tuple[X, ...]`` (``--flag a b c``), ``dict[str, X]`` (``--flag k=v k2=v2``; with
``dict[str, Any]`` values are read as YAML scalars, so ``q=80`` is an int) and a
nested dataclass, whose fields become flags of their own names and a mapping of
the same name in the file. ``metadata={"choices": (...)}`` restricts a value, in
a file as on the command line.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import pathlib
import tomllib
import types
import typing
from typing import Any, TypeVar

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of range."""


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _optional_inner(tp: Any) -> Any | None:
    """X for ``X | None`` / ``Optional[X]``, else None."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and type(None) in typing.get_args(tp):
            return args[0]
        raise TypeError(f"unsupported union {tp}: only `X | None` is")
    return None


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def add_dataclass_arguments(parser: argparse.ArgumentParser | argparse._ArgumentGroup,
                            cls: type, config_flag: bool = True, _prefix: str = "") -> None:
    """Add one option per dataclass field; defaults stay None so a config file can fill them."""
    hints = typing.get_type_hints(cls)
    if config_flag:
        parser.add_argument("--config", type=pathlib.Path, default=None,
                            help="YAML or TOML file with these options (flags override it)")
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if _is_dataclass_type(tp):
            group = (parser.add_argument_group(f.name, f.metadata.get("help"))
                     if isinstance(parser, argparse.ArgumentParser) else parser)
            add_dataclass_arguments(group, tp, config_flag=False, _prefix=f"{_prefix}{f.name}.")
            continue
        tp = _optional_inner(tp) or tp
        origin = typing.get_origin(tp)
        kwargs: dict[str, Any] = {"dest": _prefix + f.name, "default": None}
        if tp is bool and f.name.startswith("no_"):
            # BooleanOptionalAction would read "--no-memory" as memory=False, i.e. no_memory
            # False: the flag that names the field must set it.
            kwargs.update(action="store_const", const=True)
        elif tp is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif origin in (list, tuple):
            (inner, *_) = typing.get_args(tp) or (str,)
            kwargs.update(nargs="*", type=inner)
        elif origin is dict:
            kwargs.update(nargs="*", type=_key_value, metavar="KEY=VALUE")
        else:
            kwargs["type"] = tp
        if "choices" in f.metadata:
            kwargs["choices"] = f.metadata["choices"]
        elif tp is not bool:
            kwargs.setdefault("metavar", f.name.upper())  # not the dotted dest of a nested field
        help_ = f"{f.metadata.get('help', '')} (default: {_default(f)!r})"
        # argparse %-formats help strings: a literal % in a help or a default would crash --help.
        parser.add_argument(_flag(f.name), help=help_.replace("%", "%%"), **kwargs)


def _key_value(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key, value


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def load_file(path: pathlib.Path | str) -> dict[str, Any]:
    path = pathlib.Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"cannot read config file {path}: {e.strerror or e}") from e
    try:
        data = tomllib.loads(text) if path.suffix == ".toml" else yaml.safe_load(text)
    except (tomllib.TOMLDecodeError, yaml.YAMLError) as e:
        raise ConfigError(f"{path} is not valid {'TOML' if path.suffix == '.toml' else 'YAML'}: "
                          f"{e}") from e
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of options, got {type(data).__name__}")
    return data


def dataclass_from_args(cls: type[T], args: argparse.Namespace) -> T:
    """Build ``cls`` from ``--config FILE`` (if given), then the flags that were set."""
    config = getattr(args, "config", None)
    values = load_file(config) if config else {}
    _overlay(cls, values, args, "")
    return dataclass_from_dict(cls, values, source=str(config) if config else "the options")


def _overlay(cls: type, values: dict[str, Any], args: argparse.Namespace, prefix: str) -> None:
    """Write the flags set on the command line over the file's values (nested in place)."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if _is_dataclass_type(tp):
            key = next((k for k in (f.name, f.name.replace("_", "-")) if k in values), f.name)
            sub = values.get(key, {})
            if not isinstance(sub, dict):
                raise ConfigError(f"option {prefix}{f.name}: expected a mapping, got "
                                  f"{type(sub).__name__}")
            values[key] = sub
            _overlay(tp, sub, args, f"{prefix}{f.name}.")
            continue
        v = getattr(args, prefix + f.name, None)
        if v is None:
            continue
        values.pop(f.name.replace("_", "-"), None)
        tp = _optional_inner(tp) or tp
        if typing.get_origin(tp) is dict:
            vt = (typing.get_args(tp) or (str, Any))[1]
            v = {k: x if vt is str else _yaml_scalar(x) for k, x in v}
        values[f.name] = v


def _yaml_scalar(text: str) -> Any:
    # KEY=VALUE from the command line arrives as text; read it as YAML so 80 is an int.
    try:
        return yaml.safe_load(text) if text else ""
    except yaml.YAMLError:
        return text


def dataclass_from_dict(cls: type[T], data: dict[str, Any], source: str = "the options") -> T:
    """Build ``cls`` (and nested dataclasses) from a mapping, checking every value's type."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping of options, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, v in data.items():
        name = str(key).replace("-", "_")
        if name not in fields:
            raise ConfigError(f"unknown option {key!r} in {source}; known: {sorted(fields)}")
        kwargs[name] = _coerce(name, hints[name], v, fields[name], source)
    missing = [n for n, f in fields.items() if n not in kwargs
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ConfigError(f"{source}: missing required options {missing}")
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if validate is not None:
        validate()
    return obj


def _coerce(name: str, tp: Any, v: Any, f: dataclasses.Field | None, source: str) -> Any:
    def bad(expected: str) -> ConfigError:
        return ConfigError(f"option {name} in {source}: expected {expected}, got {v!r}")

    inner = _optional_inner(tp)
    if inner is not None:
        return None if v is None else _coerce(name, inner, v, f, source)
    origin = typing.get_origin(tp)
    if _is_dataclass_type(tp):
        return v if isinstance(v, tp) else dataclass_from_dict(tp, v, f"{source} [{name}]")
    if tp is Any:
        out = v
    elif tp is bool:
        if not isinstance(v, bool):
            raise bad("true or false")
        out = v
    elif tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise bad("an integer")
        out = v
    elif tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise bad("a number")
        out = float(v)
    elif tp in (str, pathlib.Path):
        if not isinstance(v, (str, pathlib.PurePath)):
            raise bad("a string")
        out = tp(v)
    elif origin in (tuple, list):
        if not isinstance(v, (list, tuple)):
            raise bad("a list")
        (item, *_) = typing.get_args(tp) or (Any,)
        items = (_coerce(f"{name}[{i}]", item, x, f, source) for i, x in enumerate(v))
        return tuple(items) if origin is tuple else list(items)
    elif origin is dict:
        if not isinstance(v, dict):
            raise bad("a mapping")
        _, vt = typing.get_args(tp) or (str, Any)
        return {str(k): _coerce(f"{name}.{k}", vt, x, None, source) for k, x in v.items()}
    else:
        raise TypeError(f"option {name}: unsupported type {tp}")
    choices = f.metadata.get("choices") if f is not None else None
    if choices is not None and out not in choices:
        raise ConfigError(f"option {name} in {source}: {out!r} is not one of {tuple(choices)}")
    return out


def expand_patterns(patterns: list[str]) -> list[pathlib.Path]:
    """Each shell pattern's matches in sorted order, or the pattern itself where nothing
    matches (so that the caller's "no such file" names it)."""
    return [pathlib.Path(m) for pat in patterns for m in (sorted(glob.glob(pat)) or [pat])]
