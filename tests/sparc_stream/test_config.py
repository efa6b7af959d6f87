"""Typed dataclass configs: argparse options, YAML/TOML files, flags over files, typed errors."""

from __future__ import annotations

import argparse
import pathlib
from dataclasses import dataclass, field
from typing import Any

import pytest

from sparc_stream.config import (
    ConfigError,
    add_dataclass_arguments,
    dataclass_from_args,
    dataclass_from_dict,
    load_file,
)


@dataclass
class Inner:
    mode: str | None = field(default=None, metadata={"help": "a mode", "choices": ("a", "b")})
    endpoints: tuple[str, ...] = field(default=(), metadata={"help": "endpoints"})
    flag: bool = field(default=False, metadata={"help": "a flag"})


@dataclass
class Outer:
    name: str = field(default="robot0", metadata={"help": "the name, 100% required"})
    count: int = field(default=3, metadata={"help": "how many"})
    rate: float = field(default=0.5, metadata={"help": "a rate"})
    seeds: tuple[int, ...] = field(default=(), metadata={"help": "seeds"})
    path: pathlib.Path | None = field(default=None, metadata={"help": "a file"})
    options: dict[str, Any] = field(default_factory=dict, metadata={"help": "KEY=VALUE"})
    labels: dict[str, str] = field(default_factory=dict, metadata={"help": "text labels"})
    kind: str = field(default="x", metadata={"help": "kind", "choices": ("x", "y")})
    inner: Inner = field(default_factory=Inner, metadata={"help": "nested options"})

    def validate(self) -> None:
        if self.count < 0:
            raise ConfigError(f"count={self.count} is negative")


def parse(*argv: str) -> Outer:
    p = argparse.ArgumentParser()
    add_dataclass_arguments(p, Outer)
    return dataclass_from_args(Outer, p.parse_args(list(argv)))


def test_defaults():
    assert parse() == Outer()


def test_flags_of_every_type():
    cfg = parse("--name", "r2", "--count", "5", "--rate", "2", "--seeds", "4", "5",
                "--path", "/tmp/x", "--options", "q=80", "on=true", "s=text", "--labels", "a=1",
                "--kind", "y", "--mode", "b", "--endpoints", "tcp/a:1", "--flag")
    assert cfg == Outer(name="r2", count=5, rate=2.0, seeds=(4, 5), path=pathlib.Path("/tmp/x"),
                        options={"q": 80, "on": True, "s": "text"}, labels={"a": "1"}, kind="y",
                        inner=Inner(mode="b", endpoints=("tcp/a:1",), flag=True))


def test_help_documents_every_option_and_survives_percent_signs():
    p = argparse.ArgumentParser()
    add_dataclass_arguments(p, Outer)
    text = p.format_help()
    for flag in ("--name", "--count", "--rate", "--seeds", "--path", "--options", "--labels",
                 "--kind", "--mode", "--endpoints", "--flag", "--no-flag", "--config"):
        assert flag in text
    assert "100% required" in text and "nested options" in text


def test_bad_flag_values_are_argparse_errors(capsys):
    for argv in (["--count", "x"], ["--kind", "z"], ["--mode", "c"], ["--options", "noequals"]):
        with pytest.raises(SystemExit):
            parse(*argv)
    assert "invalid choice" in capsys.readouterr().err


def test_yaml_file_then_flags_override(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("name: from-file\ncount: 7\nseeds: [1, 2]\noptions: {q: 20}\n"
                 "inner:\n  mode: a\n  endpoints: [tcp/x:1]\n")
    cfg = parse("--config", str(f), "--count", "9", "--endpoints", "tcp/y:2")
    assert cfg.name == "from-file" and cfg.count == 9 and cfg.seeds == (1, 2)
    assert cfg.options == {"q": 20}
    assert cfg.inner == Inner(mode="a", endpoints=("tcp/y:2",))


def test_toml_file_with_dashed_keys(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('name = "t"\nrate = 3\n[inner]\nflag = true\n')
    cfg = parse("--config", str(f))
    assert cfg.name == "t" and cfg.rate == 3.0 and cfg.inner.flag is True
    f.write_text('name = "t"\n"rate" = 1.5\n')
    assert parse("--config", str(f)).rate == 1.5


@pytest.mark.parametrize("text,match", [
    ("bogus: 1\n", "unknown option 'bogus'"),
    ("count: three\n", "option count .*expected an integer"),
    ("count: true\n", "option count .*expected an integer"),
    ("rate: fast\n", "option rate .*expected a number"),
    ("seeds: 3\n", "option seeds .*expected a list"),
    ("seeds: [1, x]\n", r"option seeds\[1\]"),
    ("kind: z\n", "'z' is not one of"),
    ("options: [1]\n", "expected a mapping"),
    ("inner: {mode: c}\n", "'c' is not one of"),
    ("inner: {flag: yes-please}\n", "expected true or false"),
    ("inner: 3\n", "inner: expected a mapping"),
    ("count: -1\n", "count=-1 is negative"),
    ("- a\n- b\n", "expected a mapping"),
])
def test_bad_file_values_name_the_option(tmp_path, text, match):
    f = tmp_path / "c.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=match):
        parse("--config", str(f))


def test_unreadable_and_invalid_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_file(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_file(bad)
    bad = tmp_path / "bad.toml"
    bad.write_text("a = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_file(bad)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert load_file(empty) == {}


def test_from_dict_checks_and_validates():
    cfg = dataclass_from_dict(Outer, {"count": 1, "inner": {"flag": True}})
    assert cfg.count == 1 and cfg.inner.flag
    with pytest.raises(ConfigError, match="negative"):
        dataclass_from_dict(Outer, {"count": -5})


@dataclass
class Required:
    needed: int = field(metadata={"help": "no default"})


def test_missing_required_option():
    with pytest.raises(ConfigError, match="missing required options"):
        dataclass_from_dict(Required, {})


def test_the_cli_reports_a_bad_option_without_a_traceback(capsys):
    from sparc_stream.cli import main

    assert main(["experts", "--episodes", "0"]) == 2
    err = capsys.readouterr().err
    assert "error" in err and "Traceback" not in err
