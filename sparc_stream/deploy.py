"""`sparc deploy certs`: a deployment's credentials, and the mutual-TLS + access-control
profile the daemons take with ``--tls-dir`` (docs/DEPLOY.md).

    sparc deploy certs --out /etc/sparc/pki --robots A B --router-host router.example
    sparc router --tls-dir /etc/sparc/pki/router                  # TLS only, ACL of A and B
    sparc server --tls-dir /etc/sparc/pki/server  --robot A --connect tls/router.example:7447
    sparc edge   --tls-dir /etc/sparc/pki/edge-A  --robot A --connect tls/router.example:7447
    sparc sim    --tls-dir /etc/sparc/pki/robot-A --robot A --connect tls/router.example:7447

``--out`` gets one folder per identity, each all that one host needs: ``ca.pem``,
``cert.pem``, ``key.pem`` and ``identity.json`` (name, role, robot). The certificate's
common name is the identity's name (``router``, ``server``, ``edge-<robot>``,
``robot-<robot>``); the router's access-control list names those common names, so what a
connection may publish or subscribe to follows from the certificate it presented, not from
anything the client says about itself. ``ca/`` holds the CA's private key: keep it off the
daemons' hosts. Running the command again with more robots adds their identities, keeps
the existing ones and rewrites the router's robot list (restart the router to apply it).

:func:`access_control` is the router's ACL, :func:`zenoh_overrides` the Zenoh config keys
of one identity's folder (the session applies them over ``--zenoh-config``), and
:func:`zenoh_config` the whole Zenoh config of an identity as JSON, for a reader or zenohd.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import pathlib
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from typing import Any

from sparc_stream import keys
from sparc_stream.config import ConfigError

log = logging.getLogger(__name__)

ROLES = ("router", "server", "edge", "robot")
FILES = ("ca.pem", "cert.pem", "key.pem")
IDENTITY = "identity.json"
DEFAULT_TLS_LISTEN = "tls/0.0.0.0:7447"
DEFAULT_ROUTER_HOSTS = ("localhost", "127.0.0.1")
# A robot name becomes a certificate subject (/CN=edge-<robot>) and a folder name: keep it
# to characters that mean nothing to openssl's -subj or to a path.
_CERT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_IP = re.compile(r"^[0-9.]+$|:")


@dataclass(frozen=True)
class Identity:
    """Who one credentials folder speaks for."""

    name: str  # the certificate's common name
    role: str  # router, server, edge or robot (the sim or the robot's own process)
    robot: str = ""  # the robot of an edge or robot identity; "" for router and server
    robots: tuple[str, ...] = ()  # the router's: the robots its access control lets in


def identity_name(role: str, robot: str = "") -> str:
    return f"{role}-{robot}" if role in ("edge", "robot") else role


# ------------------------------------------------------------------ access control

# What each role publishes, subscribes to, declares as liveliness token and watches (by
# token subscription or query), for one robot; "*" in the server's: every robot. These are
# the keys edge/daemon.py, server/daemon.py and sim_client/link.py use, nothing more.
def _role_keys(role: str, robot: str) -> dict[str, list[str]]:
    k = keys
    if role == "edge":
        return {"put": [k.of_kind(robot, "frame"), k.obs(robot), k.telemetry(robot)],
                "sub": [k.control(robot), k.obs(robot), k.of_kind(robot, "raw")],
                "token": [k.liveliness(robot, "edge")],
                "watch": [k.liveliness(robot, "server")]}
    if role == "robot":
        return {"put": [k.of_kind(robot, "raw"), k.obs(robot), k.telemetry(robot)],
                "sub": [k.actions(robot), k.telemetry(robot)],
                "token": [k.liveliness(robot, "sim")],
                "watch": [k.of_kind(robot, "alive")]}
    if role == "server":
        return {"put": [k.of_kind("*", "actions"), k.of_kind("*", "control"),
                        k.of_kind("*", "telemetry")],
                "sub": [k.of_kind("*", "frame"), k.of_kind("*", "obs")],
                "token": [f"{k.PREFIX}/*/alive/server"],
                "watch": []}
    raise ValueError(f"no access rules for role {role!r}")


# Each capability as (messages, flow) pairs the router checks. Publishing is a put coming
# in, plus the subscriber declarations going out that tell the publisher someone listens;
# subscribing is the declaration coming in and the puts going out; a watcher's token
# subscription or query comes in and the matching tokens go out.
_CAPABILITIES: dict[str, tuple[tuple[tuple[str, ...], str], ...]] = {
    "put": ((("put",), "ingress"), (("declare_subscriber",), "egress")),
    "sub": ((("declare_subscriber",), "ingress"), (("put",), "egress")),
    "token": ((("liveliness_token",), "ingress"),),
    "watch": ((("declare_liveliness_subscriber", "liveliness_query"), "ingress"),
              (("liveliness_token",), "egress")),
}


def access_control(robots: tuple[str, ...] | list[str]) -> dict[str, Any]:
    """The router's ``access_control`` section: default deny; the server, and each robot's
    edge and robot process, allowed their own keys only (subjects by certificate name)."""
    idents = [("server", "")] + [(role, r) for r in robots for role in ("edge", "robot")]
    rules, subjects, policies = [], [], []
    for role, robot in idents:
        name = identity_name(role, robot)
        subjects.append({"id": name, "cert_common_names": [name]})
        ids = []
        for cap, exprs in _role_keys(role, robot).items():
            for i, (messages, flow) in enumerate(_CAPABILITIES[cap] if exprs else ()):
                ids.append(f"{name}/{cap}/{i}")
                rules.append({"id": ids[-1], "permission": "allow", "flows": [flow],
                              "messages": list(messages), "key_exprs": exprs})
        policies.append({"id": name, "rules": ids, "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


# ------------------------------------------------------------------ credentials folders


def load_identity(tls_dir: pathlib.Path | str) -> Identity:
    """Read and check a folder of `sparc deploy certs`; a missing file is named."""
    d = pathlib.Path(tls_dir)
    if not d.is_dir():
        raise ConfigError(f"tls_dir {d} is not a directory (make one with `sparc deploy certs`)")
    for f in (*FILES, IDENTITY):
        if not (d / f).is_file():
            raise ConfigError(f"tls_dir {d}: missing {d / f} (a folder of `sparc deploy certs` "
                              f"holds {', '.join((*FILES, IDENTITY))})")
    try:
        data = json.loads((d / IDENTITY).read_text())
        ident = Identity(name=data["name"], role=data["role"], robot=data.get("robot", ""),
                         robots=tuple(data.get("robots", ())))
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ConfigError(f"{d / IDENTITY} is not an identity file: {e!r}") from e
    if ident.role not in ROLES:
        raise ConfigError(f"{d / IDENTITY}: role {ident.role!r} is not one of {ROLES}")
    return ident


def check_daemon_identity(tls_dir: pathlib.Path | str, role: str, robot: str) -> None:
    """A daemon refuses another daemon's credentials (they would be refused by the ACL)."""
    ident = load_identity(tls_dir)
    wanted = identity_name(role, robot)
    if ident.role != role or (role != "server" and ident.name != wanted):
        raise ConfigError(f"tls_dir {tls_dir} holds the credentials of {ident.name!r}; "
                          f"a {role} for robot {robot!r} needs {wanted!r}'s")


def zenoh_overrides(tls_dir: pathlib.Path | str) -> dict[str, Any]:
    """The Zenoh config keys of one identity: mutual TLS with its certificate and, for the
    router, TLS links only and the access control of its robots."""
    d = pathlib.Path(tls_dir).resolve()
    ident = load_identity(d)
    tls = "transport/link/tls/"
    out: dict[str, Any] = {tls + "root_ca_certificate": str(d / "ca.pem"),
                           tls + "enable_mtls": True}
    if ident.role == "router":
        out[tls + "listen_certificate"] = str(d / "cert.pem")
        out[tls + "listen_private_key"] = str(d / "key.pem")
        out["transport/link/protocols"] = ["tls"]
        out["access_control"] = access_control(ident.robots)
    else:
        out[tls + "connect_certificate"] = str(d / "cert.pem")
        out[tls + "connect_private_key"] = str(d / "key.pem")
        out[tls + "verify_name_on_connect"] = True
    return out


def zenoh_config(tls_dir: pathlib.Path | str, listen: tuple[str, ...] = (),
                 connect: tuple[str, ...] = ()) -> str:
    """The whole Zenoh config (JSON) of an identity: the router listening on TLS with its
    ACL, or a client of the router."""
    ident = load_identity(tls_dir)
    cfg: dict[str, Any] = {"mode": "router" if ident.role == "router" else "client",
                           "scouting": {"multicast": {"enabled": False}}}
    if ident.role == "router":
        cfg["listen"] = {"endpoints": list(listen or (DEFAULT_TLS_LISTEN,))}
    if connect:
        cfg["connect"] = {"endpoints": list(connect)}
    for path, value in zenoh_overrides(tls_dir).items():
        *parents, leaf = path.split("/")
        node = cfg
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return json.dumps(cfg, indent=2)


# ------------------------------------------------------------------ making credentials


def check_robot_name(robot: str) -> str:
    try:
        keys.check_name(robot, "robot")
    except keys.InvalidName as e:
        raise ConfigError(str(e)) from e
    if not _CERT_NAME.match(robot):
        raise ConfigError(f"robot {robot!r}: a robot with credentials is named with letters, "
                          "digits, _ . and - (it becomes a certificate subject and a folder)")
    return robot


def _openssl(*args: str, cwd: pathlib.Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise ConfigError("sparc deploy certs needs the openssl command, and none is on PATH")
    try:
        subprocess.run([exe, *args], cwd=cwd, check=True, capture_output=True, text=True,
                       timeout=120)
    except subprocess.CalledProcessError as e:
        raise ConfigError(f"openssl {args[0]} failed: {e.stderr.strip()}") from e


def _new_key(path: pathlib.Path, cwd: pathlib.Path) -> None:
    _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256",
             "-out", str(path), cwd=cwd)
    path.chmod(0o600)


def _make_ca(ca: pathlib.Path, days: int) -> None:
    ca.mkdir(parents=True, exist_ok=True)
    ca.chmod(0o700)
    _new_key(ca / "ca-key.pem", ca)
    _openssl("req", "-x509", "-new", "-key", "ca-key.pem", "-out", "ca.pem", "-days",
             str(days), "-subj", "/CN=sparc-stream-ca",
             "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=ca)


def _issue(out: pathlib.Path, ident: Identity, days: int, hosts: tuple[str, ...]) -> None:
    """A folder with the identity's key, its certificate signed by ``out/ca`` and ca.pem."""
    ca = out / "ca"
    d = out / ident.name
    d.mkdir(parents=True, exist_ok=True)
    d.chmod(0o700)
    with tempfile.TemporaryDirectory(dir=d) as tmp:
        t = pathlib.Path(tmp)
        ext = ["basicConstraints=critical,CA:FALSE", "keyUsage=critical,digitalSignature",
               "extendedKeyUsage=" + ("serverAuth,clientAuth" if ident.role == "router"
                                      else "clientAuth")]
        if hosts:
            ext.append("subjectAltName=" + ",".join(
                f"{'IP' if _IP.search(h) else 'DNS'}:{h}" for h in hosts))
        (t / "ext.cnf").write_text("\n".join(ext) + "\n")
        _new_key(t / "key.pem", t)
        _openssl("req", "-new", "-key", "key.pem", "-out", "cert.csr", "-subj",
                 f"/CN={ident.name}", cwd=t)
        _openssl("x509", "-req", "-in", "cert.csr", "-CA", str(ca / "ca.pem"), "-CAkey",
                 str(ca / "ca-key.pem"), "-CAserial", str(ca / "ca.srl"), "-CAcreateserial",
                 "-out", "cert.pem", "-days", str(days), "-extfile", "ext.cnf", cwd=t)
        shutil.copyfile(ca / "ca.pem", t / "ca.pem")
        for f in FILES:
            os.replace(t / f, d / f)
    _write_identity(d, ident)


def _write_identity(d: pathlib.Path, ident: Identity) -> None:
    data: dict[str, Any] = {"name": ident.name, "role": ident.role}
    if ident.robot:
        data["robot"] = ident.robot
    if ident.role == "router":
        data["robots"] = list(ident.robots)
    (d / IDENTITY).write_text(json.dumps(data, indent=2) + "\n")


def existing_robots(out: pathlib.Path) -> list[str]:
    """The robots that already have credentials under ``out``."""
    found = []
    for ident_file in sorted(out.glob(f"edge-*/{IDENTITY}")):
        found.append(load_identity(ident_file.parent).robot)
    return found


def make_credentials(out: pathlib.Path | str, robots: list[str] | tuple[str, ...],
                     router_hosts: tuple[str, ...] = DEFAULT_ROUTER_HOSTS,
                     days: int = 365) -> list[Identity]:
    """Make (or extend) a deployment's credentials under ``out``; return the identities
    written now. An identity whose folder exists is kept as it is; the router's robot
    list always becomes every robot with credentials there."""
    out = pathlib.Path(out)
    robots = [check_robot_name(r) for r in robots]
    if days < 1:
        raise ConfigError(f"days={days} must be at least 1")
    if not router_hosts:
        raise ConfigError("the router certificate needs at least one host name or address")
    out.mkdir(parents=True, exist_ok=True)
    if not (out / "ca" / "ca.pem").is_file():
        if any(out.glob(f"*/{IDENTITY}")):
            raise ConfigError(f"{out} holds identities but no ca/ca.pem: its CA is lost, "
                              "make the deployment's credentials again in a new folder")
        _make_ca(out / "ca", days)
    elif not (out / "ca" / "ca-key.pem").is_file():
        raise ConfigError(f"{out / 'ca' / 'ca-key.pem'} is missing: new identities cannot "
                          "be signed")
    all_robots = sorted(set(existing_robots(out)) | set(robots))
    wanted = [Identity("router", "router", robots=tuple(all_robots)),
              Identity("server", "server")]
    wanted += [Identity(identity_name(role, r), role, robot=r)
               for r in all_robots for role in ("edge", "robot")]
    made = []
    for ident in wanted:
        d = out / ident.name
        if (d / IDENTITY).is_file():
            load_identity(d)  # a broken folder is an error, not silently kept
            continue
        _issue(out, ident, days, router_hosts if ident.role == "router" else ())
        made.append(ident)
    _write_identity(out / "router", wanted[0])
    return made


# ------------------------------------------------------------------ command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=pathlib.Path, required=True,
                        help="folder of the deployment's credentials (created; an existing "
                             "one is extended with the robots not yet in it)")
    parser.add_argument("--robots", nargs="+", required=True,
                        help="robot names, each gets an edge-<robot> and a robot-<robot> "
                             "identity")
    parser.add_argument("--router-host", nargs="+", default=list(DEFAULT_ROUTER_HOSTS),
                        help="names and addresses clients connect to the router by (its "
                             "certificate's subjectAltName; default: %(default)s)")
    parser.add_argument("--days", type=int, default=365, help="validity of the certificates")


def run(args: argparse.Namespace) -> int:
    made = make_credentials(args.out, args.robots, tuple(args.router_host), args.days)
    for ident in made:
        print(f"{args.out / ident.name}: {ident.name}")
    robots = load_identity(args.out / "router").robots
    print(f"router access control: robots {', '.join(robots)}; keep {args.out / 'ca'} "
          "(the CA's private key) off the daemons' hosts")
    return 0
