"""`sparc relay` on the real path: transparent without faults, and the server's only link."""

from __future__ import annotations

import pytest
from relay_rig import RelayedEndpoints
from stream_fixtures import CAMERAS, Daemon, Robot, edge_heard_server, local, tiny_policy, wait_for

from edge.daemon import main as edge_main
from server.daemon import main as server_main
from sparc_stream import cli, session
from sparc_stream.faults import FaultConfig


def run_through_relay(faults: FaultConfig | None, steps: int, timeout: float):
    ep = RelayedEndpoints()
    with session.open_session(local(listen=(ep.robot,))) as zs, ep.relay(faults) as relay:
        robot = Robot(zs)
        edge = Daemon(edge_main, ep.edge_config("jpeg"))
        server = Daemon(server_main, ep.server_config("jpeg"), policy=tiny_policy())
        try:
            assert wait_for(lambda: robot.alive("edge") and robot.alive("server"))
            assert wait_for(lambda: edge_heard_server(robot))
            answers = [robot.step(seq, timeout=timeout) for seq in range(steps)]
            assert wait_for(lambda: robot.counters("server").get("received.obs", 0) >= steps)
            server_counters = robot.counters("server")
        finally:
            rcs = (server.close(), edge.close())
            robot.close()
        return answers, server_counters, relay.counters(), rcs


def test_without_faults_the_relay_is_transparent():
    answers, server, relay, rcs = run_through_relay(None, steps=5, timeout=10.0)
    assert rcs == (0, 0)
    assert [a.obs_seq for a in answers] == list(range(5))
    assert relay["up.forwarded.frame"] == 5 * len(CAMERAS) and relay["up.forwarded.obs"] == 5
    assert relay["down.forwarded.actions"] == 5
    assert relay["tokens_mirrored.edge"] >= 1 and relay["tokens_mirrored.server"] >= 1
    assert not [k for k in relay if ".dropped." in k or ".held." in k]
    assert server.get("rejected", 0) == 0


def test_the_relay_is_the_servers_only_path():
    faults = FaultConfig(drop=1.0, kinds=("frame",))
    answers, server, relay, rcs = run_through_relay(faults, steps=3, timeout=1.0)
    assert rcs == (0, 0) and answers == [None] * 3
    assert relay["up.dropped.frame"] == 3 * len(CAMERAS) and relay["up.forwarded.obs"] == 3
    assert server["received.obs"] == 3 and server.get("received.frame", 0) == 0


def test_relay_cli_refuses_bad_options(caplog):
    assert cli.main(["relay", "--edge-connect", "tcp/127.0.0.1:1", "--drop", "2"]) == 2
    assert "drop=2.0 is not a probability" in caplog.text
    assert cli.main(["relay", "--edge-connect", "tcp/127.0.0.1:1"]) == 2
    assert "the server side needs" in caplog.text
    with pytest.raises(SystemExit):  # argparse: not one of the choices
        cli.main(["relay", "--fault-directions", "sideways"])
