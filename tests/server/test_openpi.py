"""`--policy openpi:HOST:PORT` against openpi's own WebsocketPolicyServer, on loopback.

The far end is openpi's server class (the ``openpi-server`` package) serving this
project's shipped flow-matching policy; the near end is ``server.policy.openpi``.
Neither end is a stand-in: the server speaks openpi's msgpack-numpy over websockets
and sends its metadata on connect, exactly as it does in front of pi0.
"""

from __future__ import annotations

import pathlib
import socket
import threading
import time

import msgpack
import numpy as np
import pytest
from openpi_client import base_policy
from openpi_server.websocket_policy_server import WebsocketPolicyServer
from stream_peer import ServerUnderTest, server_config

from codec.baselines.synthetic import synthetic_frame
from codec.streams import open_encoders
from server.policy.base import PolicyError
from server.policy.openpi import KeyMap, OpenpiError, OpenpiPolicy, unpack_reply
from server.serving import DEFAULT_POLICY, load_serving_policy
from sparc_stream.config import ConfigError
from sparc_stream.daemon_config import ServerConfig
from sparc_stream.types import Observation


class ServedPolicy(base_policy.BasePolicy):
    """openpi's side of the glue: its observation dict -> our Observation -> our policy."""

    def __init__(self, policy, keys: KeyMap, reply=None) -> None:
        self.policy, self.keys, self.reply = policy, keys, reply

    def infer(self, obs: dict) -> dict:
        if self.reply is not None:
            return self.reply
        chunk = self.policy.infer(Observation(
            images={cam: obs[key] for cam, key in self.keys.images.items()},
            state=np.array(obs[self.keys.state]), instruction=obs[self.keys.prompt]))
        return {self.keys.actions: chunk.actions}


def serve(policy, **kw) -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = WebsocketPolicyServer(policy, host="127.0.0.1", port=port,
                                   metadata={"policy": "sparc-default", **kw})
    threading.Thread(target=server.serve_forever, daemon=True).start()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return port
        time.sleep(0.05)
    raise RuntimeError("openpi server did not come up")


@pytest.fixture(scope="module")
def shipped():
    from server.policy import load_policy

    return load_policy(DEFAULT_POLICY)


def observation(seed: int = 0) -> Observation:
    rng = np.random.default_rng(seed)
    return Observation(images={c: synthetic_frame(128, 128, seed=i + seed)
                               for i, c in enumerate(KeyMap().images)},
                       state=rng.normal(size=9).astype(np.float32),
                       instruction="pick up the red cube", seq=7)


def test_the_remote_shipped_policy_answers_what_it_answers_locally(shipped):
    port = serve(ServedPolicy(shipped, KeyMap()))
    remote = load_serving_policy(ServerConfig(policy=f"openpi:127.0.0.1:{port}"))
    try:
        assert remote.metadata["policy"] == "sparc-default"
        assert remote.chunk_size == shipped.chunk_size and remote.cameras == shipped.cameras
        for seed in range(3):
            obs = observation(seed)
            got = remote.infer(obs)
            np.testing.assert_array_equal(got.actions, shipped.infer(obs).actions)
            assert got.obs_seq == 7 and got.timings["remote_infer_ms"] > 0
    finally:
        remote.close()


def test_sparc_server_serves_the_remote_policys_chunks(shipped):
    # The whole server: frames in over Zenoh (raw codec: the policy sees the exact pixels),
    # decoded, forwarded to openpi's server, its chunk published back to the robot.
    port = serve(ServedPolicy(shipped, KeyMap()))
    cameras = tuple(KeyMap().images)
    cfg = server_config(cameras=cameras, codec="raw", policy=f"openpi:127.0.0.1:{port}")
    encoders = open_encoders("raw", cameras)
    with ServerUnderTest(cfg) as peer:
        for seq in range(3):
            obs = observation(seq)
            frames = {c: encoders[c].encode(obs.images[c], obs.state) for c in cameras}
            answer = peer.send(seq, frames, obs.state)
            local = shipped.infer(obs)  # the instruction the peer sends is this one too
            np.testing.assert_array_equal(answer.actions, local.actions)
            assert answer.timings["policy_ms"] > 0
    assert peer.code == 0


def test_a_remote_whose_actions_do_not_fit_is_refused_at_start_up():
    port = serve(ServedPolicy(None, KeyMap(), reply={"actions": np.zeros((10, 8), np.float32)}))
    with pytest.raises(OpenpiError, match=r"shape \(10, 8\).*x 7 actions"):
        OpenpiPolicy("127.0.0.1", port)
    port = serve(ServedPolicy(None, KeyMap(), reply={"action": np.zeros((10, 7), np.float32)}))
    with pytest.raises(OpenpiError, match=r"reply key 'actions' is.*reply keys \['action'"):
        OpenpiPolicy("127.0.0.1", port)


def test_a_key_map_renames_what_goes_to_the_remote(shipped, tmp_path):
    km = tmp_path / "keys.yaml"
    km.write_text("images: {agentview: cam_high, robot0_eye_in_hand: cam_wrist, sideview: "
                  "cam_side}\nstate: qpos\nprompt: task\nactions: action_chunk\n")
    keys = KeyMap.from_yaml(km)
    port = serve(ServedPolicy(shipped, keys))
    remote = OpenpiPolicy.from_spec(f"openpi:127.0.0.1:{port}", {"key_map": str(km)})
    np.testing.assert_array_equal(remote.infer(observation()).actions,
                                  shipped.infer(observation()).actions)
    remote.close()
    (tmp_path / "bad.yaml").write_text("imgs: {}\n")
    with pytest.raises(ConfigError, match=r"unknown keys \['imgs'\]"):
        KeyMap.from_yaml(tmp_path / "bad.yaml")
    with pytest.raises(ConfigError, match="openpi:HOST:PORT"):
        OpenpiPolicy.from_spec("openpi:localhost", {})


def test_nobody_listening_is_a_clear_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(PolicyError, match=f"cannot reach the openpi policy at ws://127.0.0.1:{port}"):
        OpenpiPolicy("127.0.0.1", port, timeout_s=2)


def test_replies_are_read_strictly():
    def array(dtype: str, shape, data: bytes) -> bytes:
        return msgpack.packb({"actions": {b"__ndarray__": True, b"data": data, b"dtype": dtype,
                                          b"shape": shape}})

    ok = unpack_reply(array("<f4", [2, 7], np.ones((2, 7), np.float32).tobytes()))
    assert ok["actions"].shape == (2, 7)
    with pytest.raises(OpenpiError, match="dtype object"):  # pointers from the network
        unpack_reply(array("|O", [1], b"\0" * 8))
    with pytest.raises(OpenpiError, match="malformed array"):
        unpack_reply(array("<f4", [2, 7], b"\0" * 8))
    with pytest.raises(OpenpiError, match="remote policy error: ValueError: boom"):
        unpack_reply("Traceback (most recent call last):\nValueError: boom\n")


def test_the_documented_key_map_is_the_default():
    shipped = KeyMap.from_yaml(pathlib.Path(__file__).parents[2] / "deploy/openpi/keys.yaml")
    assert shipped == KeyMap()
    assert tuple(KeyMap().images) == ("agentview", "robot0_eye_in_hand", "sideview")
