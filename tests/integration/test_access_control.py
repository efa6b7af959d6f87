"""The deploy profile on loopback: real TLS, a real `sparc router` with the access control
`sparc deploy certs` derives, real Zenoh sessions built from each identity's --tls-dir.

Every refusal is checked beside a positive control in the same test, through the same
router and at the same time: the allowed publisher's messages arrive while the forbidden
one's never do, so a test cannot pass because nothing was routed at all.
"""

from __future__ import annotations

import contextlib
import json
import pathlib
import shutil
import threading
import time

import pytest
import zenoh
from loopback import wait_for

from sparc_stream import deploy, router
from sparc_stream.config import ConfigError
from sparc_stream.daemon_config import EdgeConfig, ServerConfig, SimConfig
from sparc_stream.session import SessionError, ZenohConfig, loopback, open_session

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None,
                                reason="no openssl to make certificates")

ROBOTS = ("A", "B", "robot0")


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("pki")
    deploy.make_credentials(out, ROBOTS, days=2)
    return out


def _tls_endpoint() -> str:
    # By name: the router's certificate holds DNS:localhost, and clients verify it.
    return f"tls/localhost:{loopback().rsplit(':', 1)[1]}"


class Router:
    """`sparc router --tls-dir` on a thread (``acl``: open a patched config instead)."""

    def __init__(self, tls_dir: pathlib.Path, acl: dict | None = None) -> None:
        self.endpoint = _tls_endpoint()
        self.stop = threading.Event()
        if acl is None:
            cfg = ZenohConfig(tls_dir=tls_dir, listen=(self.endpoint,))
            self.thread = threading.Thread(target=router.main, args=(cfg, self.stop))
        else:
            self.thread = threading.Thread(target=self._patched, args=(tls_dir, acl))
        self.thread.start()
        time.sleep(0.5)  # the router's session opens

    def _patched(self, tls_dir: pathlib.Path, acl: dict) -> None:
        cfg = json.loads(deploy.zenoh_config(tls_dir, listen=(self.endpoint,)))
        cfg["access_control"] = acl
        with zenoh.open(zenoh.Config.from_json5(json.dumps(cfg))):
            self.stop.wait()

    def client(self, tls_dir: pathlib.Path) -> zenoh.Session:
        return open_session(ZenohConfig(tls_dir=tls_dir, connect=(self.endpoint,)))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(10)
        assert not self.thread.is_alive(), "router did not stop"


@pytest.fixture(scope="module")
def hub(pki):
    r = Router(pki / "router")
    yield r
    r.close()


class Inbox:
    """Every payload a session's subscriber on ``key_expr`` receives."""

    def __init__(self, zs: zenoh.Session, key_expr: str) -> None:
        self._got: list[bytes] = []
        self._lock = threading.Lock()
        self._sub = zs.declare_subscriber(key_expr, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._got.append(sample.payload.to_bytes())

    def count(self, payload: bytes) -> int:
        with self._lock:
            return self._got.count(payload)

    def payloads(self) -> set[bytes]:
        with self._lock:
            return set(self._got)

    def close(self) -> None:
        self._sub.undeclare()


def race(inbox: Inbox, allowed: tuple[zenoh.Session, str, bytes],
         *forbidden: tuple[zenoh.Session, str, bytes], arrivals: int = 10,
         timeout: float = 15.0, sending: bool = False) -> None:
    """Put from every publisher in turn until the allowed one's payload has arrived
    ``arrivals`` times and at least 1 s has passed; then the forbidden ones' must not have.
    ``sending``: first wait until every publisher's session knows of the subscriber (so
    it does send, and only the router can stop it)."""
    pubs = [(zs.declare_publisher(key), payload) for zs, key, payload in (allowed, *forbidden)]
    try:
        if sending:
            assert wait_for(lambda: all(p.matching_status.matching for p, _ in pubs), 10)
        start = time.monotonic()
        while time.monotonic() - start < timeout:
            for pub, payload in pubs:
                pub.put(payload)
            if inbox.count(allowed[2]) >= arrivals and time.monotonic() - start > 1.0:
                break
            time.sleep(0.02)
        time.sleep(0.3)  # whatever was in flight lands
    finally:
        for pub, _ in pubs:
            pub.undeclare()
    assert inbox.count(allowed[2]) >= arrivals, "positive control: allowed messages missing"
    leaked = inbox.payloads() & {payload for _, _, payload in forbidden}
    assert not leaked, f"forbidden messages reached the subscriber: {sorted(leaked)}"


def only(pki: pathlib.Path, hub: Router, key: str, receiver: str, allowed: str,
         *forbidden: str, sub_key: str = "", sending: bool = False) -> None:
    """Of these identities (each with a session of its own: a put reaches a subscriber
    of its own session without the router), ``receiver`` gets ``allowed``'s puts on
    ``key`` and none of the ``forbidden`` ones'."""
    with contextlib.ExitStack() as stack:
        def session(name: str) -> zenoh.Session:
            return stack.enter_context(hub.client(pki / name))

        inbox = Inbox(session(receiver), sub_key or key)
        stack.callback(inbox.close)
        race(inbox, (session(allowed), key, allowed.encode()),
             *[(session(n), key, n.encode()) for n in forbidden], sending=sending)


# ------------------------------------------------------------------ who may publish what


def test_robot_a_edge_frames_reach_the_server_robot_b_frames_do_not(pki, hub):
    only(pki, hub, "sparc/A/frame/front", "server", "edge-A", "edge-B", "robot-B", "robot-A",
         sub_key="sparc/A/frame/*")


def test_only_the_server_publishes_actions(pki, hub):
    """Neither robot B's credentials nor robot A's own edge or robot process may put
    actions for A; the server's reach A's robot process."""
    only(pki, hub, "sparc/A/actions", "robot-A", "server", "edge-A", "edge-B", "robot-B",
         "robot-A")


def test_only_the_server_asks_edges_for_refreshes(pki, hub):
    only(pki, hub, "sparc/A/control", "edge-A", "server", "robot-A", "edge-B")


def test_only_a_robots_own_process_sends_its_edge_raw_frames(pki, hub):
    only(pki, hub, "sparc/A/raw/front", "edge-A", "robot-A", "robot-B", "edge-B", "server")


def test_the_router_itself_refuses_a_wrong_robots_put(pki):
    """The refusal is the router's, not the publisher's own session: with a list that
    tells edge-B of every subscriber (so its session sends, as a hostile client would),
    its puts on A's keys are still dropped on the way in."""
    acl = deploy.access_control(ROBOTS)
    acl["rules"].append({"id": "tell-edge-B-everything", "permission": "allow",
                         "flows": ["egress"], "messages": ["declare_subscriber"],
                         "key_exprs": ["sparc/**"]})
    next(p for p in acl["policies"] if p["id"] == "edge-B")["rules"].append(
        "tell-edge-B-everything")
    r = Router(pki / "router", acl=acl)
    try:
        only(pki, r, "sparc/A/frame/front", "server", "edge-A", "edge-B",
             sub_key="sparc/A/frame/*", sending=True)
        only(pki, r, "sparc/A/actions", "robot-A", "server", "edge-B", sending=True)
    finally:
        r.close()


def test_a_wrong_robot_cannot_subscribe_to_another_robots_frames(pki, hub):
    with hub.client(pki / "server") as server, hub.client(pki / "edge-B") as edge_b, \
            hub.client(pki / "edge-A") as edge_a:
        theirs, ours = Inbox(edge_b, "sparc/A/frame/*"), Inbox(server, "sparc/A/frame/*")
        try:
            race(ours, (edge_a, "sparc/A/frame/front", b"edge-A"))
            assert theirs.payloads() == set()
        finally:
            theirs.close()
            ours.close()


def test_a_wrong_robot_cannot_fake_a_servers_liveliness_token(pki, hub):
    with hub.client(pki / "robot-A") as robot_a, hub.client(pki / "edge-A") as edge_a, \
            hub.client(pki / "edge-B") as edge_b:
        fake = edge_b.liveliness().declare_token("sparc/A/alive/server")
        real = edge_a.liveliness().declare_token("sparc/A/alive/edge")
        try:
            def alive() -> set[str]:
                return {str(r.ok.key_expr) for r in
                        robot_a.liveliness().get("sparc/A/alive/*", timeout=0.5)
                        if r.ok is not None}

            assert wait_for(lambda: "sparc/A/alive/edge" in alive(), 10)
            time.sleep(0.5)
            assert alive() == {"sparc/A/alive/edge"}
        finally:
            fake.undeclare()
            real.undeclare()


# ------------------------------------------------------------------ who may connect


def _plain_client(tmp_path: pathlib.Path, hub: Router, ca: pathlib.Path,
                  tls: dict | None = None) -> ZenohConfig:
    cfg = {"mode": "client", "transport": {"link": {"tls": {
        "root_ca_certificate": str(ca), "enable_mtls": True, **(tls or {})}}}}
    path = tmp_path / "client.json5"
    path.write_text(json.dumps(cfg))
    return ZenohConfig(zenoh_config=path, connect=(hub.endpoint,))


def test_a_client_without_a_deployment_certificate_is_refused(pki, hub, tmp_path):
    other = tmp_path / "other-pki"
    deploy.make_credentials(other, ["A"], days=2)
    refused = {
        "no certificate": _plain_client(tmp_path, hub, pki / "router" / "ca.pem"),
        "another CA's edge-A": ZenohConfig(tls_dir=other / "edge-A", connect=(hub.endpoint,)),
        "plain tcp": ZenohConfig(mode="client",
                                 connect=(hub.endpoint.replace("tls/", "tcp/"),)),
    }
    with hub.client(pki / "server") as server, hub.client(pki / "edge-A") as edge_a:
        inbox = Inbox(server, "sparc/A/frame/*")
        try:
            for what, cfg in refused.items():
                with pytest.raises(SessionError, match="cannot open a zenoh session"):
                    open_session(cfg).close()
                    pytest.fail(f"{what}: the router let it in")
            race(inbox, (edge_a, "sparc/A/frame/front", b"edge-A"))  # the router serves
        finally:
            inbox.close()


# ------------------------------------------------------------------ the daemons


@pytest.mark.parametrize("robot_host", ["clients", "peers"])
def test_edge_and_server_daemons_stream_through_the_profile(pki, hub, robot_host):
    """The real edge and server with --tls-dir, a robot with robot0's credentials: every
    key the daemons use is in the access control (frames, obs, control, actions,
    telemetry, liveliness), or no observation would be answered. ``peers``: the robot
    and its edge also meet directly on loopback, as docs/DEPLOY.md suggests."""
    from stream_fixtures import CAMERAS, ROBOT, SIZE, Daemon, Robot, edge_heard_server, tiny_policy

    from edge.daemon import main as edge_main
    from server.daemon import main as server_main

    def tls(name: str, **kw) -> ZenohConfig:
        return ZenohConfig(tls_dir=pki / name, connect=(hub.endpoint, *kw.pop("connect", ())),
                           **kw)

    peer = dict(mode="peer", gossip_scouting=False, scouting_delay_ms=0)
    local = loopback()
    edge_zenoh, robot_zenoh = ((tls(f"edge-{ROBOT}"), tls(f"robot-{ROBOT}"))
                               if robot_host == "clients" else
                               (tls(f"edge-{ROBOT}", listen=(local,), **peer),
                                tls(f"robot-{ROBOT}", connect=(local,), **peer)))
    with open_session(robot_zenoh) as zs:
        robot = Robot(zs)
        edge = Daemon(edge_main, EdgeConfig(
            robot=ROBOT, cameras=CAMERAS, image_height=SIZE, image_width=SIZE, codec="jpeg",
            telemetry_period_s=0.2, zenoh=edge_zenoh))
        server = None
        try:
            assert wait_for(lambda: robot.alive("edge"), 30)
            server = Daemon(server_main, ServerConfig(
                robot=ROBOT, cameras=CAMERAS, codec="jpeg", telemetry_period_s=0.2,
                server_id="tls-server", zenoh=tls("server")), policy=tiny_policy())
            assert wait_for(lambda: robot.alive("server") and edge_heard_server(robot), 30)
            answers = [robot.step(seq, timeout=20) for seq in range(3)]
        finally:
            rcs = (server.close() if server else 0, edge.close())
            robot.close()
    assert rcs == (0, 0)
    assert [a.obs_seq if a else None for a in answers] == [0, 1, 2]
    assert all(a.server_id == "tls-server" for a in answers)


def test_a_daemon_refuses_credentials_that_are_not_its_own(pki):
    with pytest.raises(ConfigError, match="credentials of 'edge-B'.*needs 'edge-A'"):
        EdgeConfig(robot="A", zenoh=ZenohConfig(tls_dir=pki / "edge-B")).validate()
    with pytest.raises(ConfigError, match="credentials of 'edge-A'.*needs 'server'"):
        ServerConfig(robot="A", zenoh=ZenohConfig(tls_dir=pki / "edge-A")).validate()
    with pytest.raises(ConfigError, match="needs 'robot-A'"):
        SimConfig(robot="A", zenoh=ZenohConfig(tls_dir=pki / "edge-A")).validate()
    with pytest.raises(ConfigError, match="do not go with mode router"):
        ZenohConfig(tls_dir=pki / "edge-A", mode="router").validate()
    with pytest.raises(ConfigError, match="tls/ endpoints only"):
        ZenohConfig(tls_dir=pki / "router", listen=("tcp/0.0.0.0:7447",)).validate()
    ServerConfig(robot="B", zenoh=ZenohConfig(tls_dir=pki / "server")).validate()


def test_a_missing_credential_file_is_named(pki, tmp_path):
    broken = tmp_path / "edge-A"
    shutil.copytree(pki / "edge-A", broken)
    (broken / "key.pem").unlink()
    with pytest.raises(ConfigError, match=f"missing {broken / 'key.pem'}"):
        EdgeConfig(robot="A", zenoh=ZenohConfig(tls_dir=broken)).validate()
    with pytest.raises(ConfigError, match="is not a directory"):
        ZenohConfig(tls_dir=tmp_path / "nowhere").validate()
