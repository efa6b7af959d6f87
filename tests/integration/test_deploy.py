"""deploy/: the Zenoh configs load, every shipped command line parses, the router routes,
and the TLS example works with freshly generated certificates."""

from __future__ import annotations

import argparse
import pathlib
import re
import shlex
import shutil
import subprocess
import threading
import time

import pytest
import yaml
import zenoh

from sparc_stream import cli, router
from sparc_stream.config import add_dataclass_arguments, dataclass_from_args
from sparc_stream.daemon_config import EdgeConfig, ServerConfig, SimConfig
from sparc_stream.session import ZenohConfig, config_from_args, loopback, open_session
from sparc_stream.session import add_arguments as add_zenoh_arguments

DEPLOY = pathlib.Path(__file__).parents[2] / "deploy"
MODES = {"peer.json5": "peer", "client.json5": "client", "router.json5": "router",
         "tls-client.json5": "client", "tls-router.json5": "router"}


CONFIGS = {"edge": EdgeConfig, "server": ServerConfig, "sim": SimConfig}


def parse(argv: list[str]) -> tuple[str, ZenohConfig, object]:
    """(command, its Zenoh options, its config) of a `sparc ...` command line, checked with
    the options the command documents (the config classes; no daemon module imported)."""
    command, rest = argv[0], argv[1:]
    assert command in cli.COMMANDS
    parser = argparse.ArgumentParser(prog=f"sparc {command}", exit_on_error=False)
    if command == "router":
        add_zenoh_arguments(parser)
        args = parser.parse_args(rest)
        return command, config_from_args(args), None
    add_dataclass_arguments(parser, CONFIGS[command])
    args = parser.parse_args(rest)
    if args.config is not None:  # /etc/sparc/*.yaml of the units: not on this machine
        args.config = None
    cfg = dataclass_from_args(CONFIGS[command], args)
    return command, cfg.zenoh, cfg


@pytest.mark.parametrize("name,mode", sorted(MODES.items()))
def test_zenoh_configs_load(name, mode):
    cfg = zenoh.Config.from_file(str(DEPLOY / "zenoh" / name))
    assert cfg.get_json("mode") == f'"{mode}"'
    assert cfg.get_json("scouting/multicast/enabled") == "false"


def test_compose_commands_parse():
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    commands = {name: [str(a) for a in svc["command"]]
                for name, svc in compose["services"].items()}
    assert set(commands) == {"router", "server", "edge", "sim"}
    for name, argv in commands.items():
        command, zcfg, _ = parse(argv)
        assert command == name
        assert zcfg.connect == () or zcfg.connect == ("tcp/router:7447",)
        assert (DEPLOY.parent / zcfg.zenoh_config).is_file()


def test_systemd_units_parse():
    for unit in sorted((DEPLOY / "systemd").glob("*.service")):
        # The units run from an install in /opt/sparc-stream: this checkout stands in for it.
        text = unit.read_text().replace("\\\n", " ").replace("/opt/sparc-stream",
                                                              str(DEPLOY.parent))
        (line,) = re.findall(r"^ExecStart=(.*)$", text, flags=re.M)
        argv = shlex.split(line)
        assert argv[0].endswith("/sparc")
        command, zcfg, _ = parse(argv[1:])
        assert command == unit.stem.removeprefix("sparc-")
        assert zcfg.zenoh_config.name.endswith(".json5")


@pytest.mark.parametrize("cls,name", [(EdgeConfig, "edge"), (ServerConfig, "server")])
def test_example_yaml_configs_load(cls, name):
    parser = argparse.ArgumentParser()
    add_dataclass_arguments(parser, cls)
    path = DEPLOY / "systemd" / f"{name}.example.yaml"
    cfg = dataclass_from_args(cls, parser.parse_args(["--config", str(path)]))
    assert cfg.robot == "robot0" and cfg.zenoh.mode == "peer"


def _roundtrip(client: ZenohConfig) -> int:
    with open_session(client) as a, open_session(client) as b:
        got = []
        b.declare_subscriber("sparc/robot0/telemetry", lambda s: got.append(s))
        deadline = time.monotonic() + 5
        while not got and time.monotonic() < deadline:
            a.put("sparc/robot0/telemetry", b"hi")
            time.sleep(0.1)
        return len(got)


def _serve_router(cfg: ZenohConfig):
    stop = threading.Event()
    t = threading.Thread(target=router.main, args=(cfg, stop), daemon=True)
    t.start()
    time.sleep(1.0)  # the router's session opens
    return stop, t


def test_router_routes_between_two_clients():
    ep = loopback()
    stop, t = _serve_router(ZenohConfig(listen=(ep,)))
    try:
        assert _roundtrip(ZenohConfig(mode="client", connect=(ep,))) > 0
    finally:
        stop.set()
        t.join(5)
    assert not t.is_alive()


def _certificates(d: pathlib.Path) -> None:
    def ssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True, timeout=60)

    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca-key.pem", "-out",
        "ca.pem", "-days", "2", "-subj", "/CN=sparc-test-ca")
    (d / "san.ext").write_text("subjectAltName=DNS:localhost\n")
    for name in ("router", "client"):
        ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}-key.pem", "-out",
            f"{name}.csr", "-subj", f"/CN={name}")
        ssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem",
            "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", "san.ext")


@pytest.mark.skipif(shutil.which("openssl") is None, reason="no openssl to make certificates")
def test_tls_example_configs_route_and_refuse_plain_tcp(tmp_path):
    _certificates(tmp_path)
    for name in ("tls-router.json5", "tls-client.json5"):
        text = (DEPLOY / "zenoh" / name).read_text().replace("/etc/sparc/tls", str(tmp_path))
        (tmp_path / name).write_text(text)
    port = loopback().rsplit(":", 1)[1]
    stop, t = _serve_router(ZenohConfig(zenoh_config=tmp_path / "tls-router.json5",
                                        listen=(f"tls/localhost:{port}",)))
    try:
        client = ZenohConfig(zenoh_config=tmp_path / "tls-client.json5",
                             connect=(f"tls/localhost:{port}",))
        assert _roundtrip(client) > 0
        plain = ZenohConfig(mode="client", connect=(f"tcp/localhost:{port}",))
        with pytest.raises(Exception, match="cannot open a zenoh session"):
            open_session(plain).close()
    finally:
        stop.set()
        t.join(5)
