"""`sparc deploy certs` and the profile it feeds (the routing itself: tests/integration/
test_access_control.py)."""

from __future__ import annotations

import json
import shutil
import stat
import subprocess

import pytest
import zenoh

from sparc_stream import cli, deploy
from sparc_stream.config import ConfigError

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None,
                                reason="no openssl to make certificates")


def _subject(cert) -> str:
    return subprocess.run(["openssl", "x509", "-in", str(cert), "-noout", "-subject",
                           "-ext", "subjectAltName"], capture_output=True, text=True,
                          check=True).stdout


def test_certs_make_one_folder_per_identity_and_extend_an_existing_one(tmp_path, capsys):
    out = tmp_path / "pki"
    assert cli.main(["deploy", "certs", "--out", str(out), "--robots", "A",
                     "--router-host", "router.example", "10.0.0.3", "--days", "2"]) == 0
    names = {"router", "server", "edge-A", "robot-A"}
    assert {p.name for p in out.iterdir()} == names | {"ca"}
    for name in names:
        ident = deploy.load_identity(out / name)
        assert ident.name == name
        assert f"CN = {name}" in _subject(out / name / "cert.pem")
        assert stat.S_IMODE((out / name / "key.pem").stat().st_mode) == 0o600
        assert not (out / name / "ca-key.pem").exists()
        subprocess.run(["openssl", "verify", "-CAfile", str(out / name / "ca.pem"),
                        str(out / name / "cert.pem")], check=True, capture_output=True)
    assert "DNS:router.example, IP Address:10.0.0.3" in _subject(out / "router" / "cert.pem")
    assert deploy.load_identity(out / "edge-A") == deploy.Identity("edge-A", "edge", "A")
    assert deploy.load_identity(out / "router").robots == ("A",)

    kept = (out / "edge-A" / "cert.pem").read_bytes()
    assert cli.main(["deploy", "certs", "--out", str(out), "--robots", "B"]) == 0
    assert (out / "edge-A" / "cert.pem").read_bytes() == kept
    assert deploy.load_identity(out / "router").robots == ("A", "B")
    assert (out / "edge-B" / "cert.pem").is_file()
    assert "robots A, B" in capsys.readouterr().out


@pytest.mark.parametrize("robot", ["a/b", "*", "x,CN=server", "-lead"])
def test_a_robot_name_that_cannot_be_a_certificate_subject_is_refused(tmp_path, robot):
    with pytest.raises(ConfigError, match="robot"):
        deploy.make_credentials(tmp_path, [robot])
    assert not (tmp_path / "ca").exists()


def test_the_access_control_names_only_each_identitys_own_keys():
    acl = deploy.access_control(["A", "B"])
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    by_subject = {p["subjects"][0]: [rules[i] for i in p["rules"]] for p in acl["policies"]}
    assert {s["id"]: s["cert_common_names"] for s in acl["subjects"]} == {
        n: [n] for n in ("server", "edge-A", "robot-A", "edge-B", "robot-B")}

    def allowed(subject: str, message: str, flow: str) -> set[str]:
        return {k for r in by_subject[subject] if message in r["messages"]
                and flow in r["flows"] for k in r["key_exprs"]}

    assert allowed("edge-A", "put", "ingress") == {
        "sparc/A/frame/*", "sparc/A/obs", "sparc/A/telemetry"}
    assert allowed("robot-A", "put", "ingress") == {
        "sparc/A/raw/*", "sparc/A/obs", "sparc/A/telemetry"}
    assert allowed("server", "put", "ingress") == {
        "sparc/*/actions", "sparc/*/control", "sparc/*/telemetry"}
    assert allowed("edge-A", "liveliness_token", "ingress") == {"sparc/A/alive/edge"}
    assert allowed("server", "liveliness_token", "ingress") == {"sparc/*/alive/server"}
    for subject in ("edge-A", "robot-A"):
        every = {k for r in by_subject[subject] for k in r["key_exprs"]}
        assert all(k.startswith("sparc/A/") for k in every), (subject, every)
    assert not any("delete" in r["messages"] or "query" in r["messages"]
                   for r in acl["rules"])


def test_each_identitys_zenoh_config_loads(tmp_path):
    deploy.make_credentials(tmp_path, ["A"], days=2)
    for name in ("router", "server", "edge-A", "robot-A"):
        text = deploy.zenoh_config(tmp_path / name, connect=("tls/router.example:7447",))
        cfg = zenoh.Config.from_json5(text)
        tls = json.loads(cfg.get_json("transport/link/tls"))
        assert tls["enable_mtls"] is True
        assert tls["root_ca_certificate"] == str((tmp_path / name / "ca.pem").resolve())
        if name == "router":
            assert json.loads(cfg.get_json("mode")) == "router"
            assert json.loads(cfg.get_json("transport/link/protocols")) == ["tls"]
            assert json.loads(cfg.get_json("access_control/enabled")) is True
        else:
            assert json.loads(cfg.get_json("mode")) == "client"
            assert tls["connect_certificate"].endswith(f"{name}/cert.pem")


def test_a_folder_whose_ca_is_lost_is_not_extended(tmp_path):
    deploy.make_credentials(tmp_path, ["A"], days=2)
    shutil.rmtree(tmp_path / "ca")
    with pytest.raises(ConfigError, match="no ca/ca.pem"):
        deploy.make_credentials(tmp_path, ["B"])
