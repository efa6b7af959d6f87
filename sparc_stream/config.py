"""Typed configuration: dataclasses with help text beside each field, turned into
argparse options and loadable from a YAML/TOML file that the CLI then overrides.

    @dataclass
    class EdgeConfig:
        robot: str = field(default="robot0", metadata={"help": "robot name in key expressions"})

    add_dataclass_arguments(parser, EdgeConfig)
    cfg = dataclass_from_args(EdgeConfig, args)          # --config FILE, then flags
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import tomllib
import typing
from typing import Any, TypeVar

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of range."""


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls: type, config_flag: bool = True):
    """Add one option per dataclass field; defaults stay None so a config file can fill them."""
    hints = typing.get_type_hints(cls)
    if config_flag:
        parser.add_argument("--config", type=pathlib.Path, default=None,
                            help="YAML or TOML file with these options (flags override it)")
    for f in dataclasses.fields(cls):
        help_ = f.metadata.get("help", "")
        default = _default(f)
        tp = hints[f.name]
        origin = typing.get_origin(tp)
        kwargs: dict[str, Any] = {"dest": f.name, "default": None}
        if tp is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif origin in (list, tuple):
            (inner, *_) = typing.get_args(tp) or (str,)
            kwargs.update(nargs="*", type=inner)
        elif origin is typing.Union or str(origin) == "types.UnionType":
            inner = next(a for a in typing.get_args(tp) if a is not type(None))
            kwargs["type"] = inner
        else:
            kwargs["type"] = tp
        if "choices" in f.metadata:
            kwargs["choices"] = f.metadata["choices"]
        parser.add_argument(_flag(f.name), help=f"{help_} (default: {default!r})", **kwargs)


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return None


def load_file(path: pathlib.Path) -> dict[str, Any]:
    text = pathlib.Path(path).read_text()
    if str(path).endswith(".toml"):
        data = tomllib.loads(text)
    else:
        data = yaml.safe_load(text) or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of options, got {type(data).__name__}")
    return data


def dataclass_from_args(cls: type[T], args: argparse.Namespace) -> T:
    values: dict[str, Any] = {}
    if getattr(args, "config", None):
        values.update(load_file(args.config))
    names = {f.name for f in dataclasses.fields(cls)}
    for key in list(values):
        norm = key.replace("-", "_")
        if norm not in names:
            raise ConfigError(f"unknown option {key!r} in {args.config}; known: {sorted(names)}")
        values[norm] = values.pop(key)
    for name in names:
        v = getattr(args, name, None)
        if v is not None:
            values[name] = v
    hints = typing.get_type_hints(cls)
    for name, v in values.items():
        if hints[name] is tuple or typing.get_origin(hints[name]) is tuple:
            values[name] = tuple(v)
    obj = cls(**values)
    validate = getattr(obj, "validate", None)
    if validate is not None:
        validate()
    return obj
