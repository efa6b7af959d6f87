"""`sparc server --rerun`: the recording read back with rerun's own API.

A server (``server.daemon.main``, its own Zenoh session and threads) serves a tiny
policy on loopback; the test publishes observations and frames encoded by the
shipped hyperprior codec, then opens the ``.rrd`` and checks the decoded frames,
the bit-allocation and mask images and the latency against what a second decoder
computes from the same frames.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest
import torch
from policy_fixtures import tiny_config

from codec.allocation import bits_and_mask, coded_bits
from codec.baselines.synthetic import synthetic_frame
from codec.streams import open_decoders, open_encoders
from server.daemon import main
from server.policy.flow import FlowPolicy
from sparc_stream import keys, session, wire
from sparc_stream.daemon_config import ServerConfig
from sparc_stream.recording import heat
from sparc_stream.session import MessagePublisher, ZenohConfig
from sparc_stream.telemetry import Metrics

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

ROBOT, SIZE, N_OBS = "robot0", 64, 3
CAMS = ("agentview", "robot0_eye_in_hand")


def zcfg(**kw) -> ZenohConfig:
    return ZenohConfig(mode="peer", multicast_scouting=False, gossip_scouting=False,
                       scouting_delay_ms=0, **kw)


def read_back(path) -> dict[str, dict[int, list]]:
    """entity path -> obs_seq -> the logged rows (images as HxWxC uint8, scalars as floats)."""
    out: dict[str, dict[int, list]] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        if "obs_seq" not in batch.schema.names:
            continue
        rows = out.setdefault(chunk.entity_path, {})
        seqs = batch.column("obs_seq").to_pylist()
        if "Image:buffer" in batch.schema.names:
            bufs, fmts = batch.column("Image:buffer").to_pylist(), batch.column(
                "Image:format").to_pylist()
            values = [np.array(b[0], np.uint8).reshape(f[0]["height"], f[0]["width"], -1)
                      for b, f in zip(bufs, fmts, strict=True)]
        else:
            values = [v[0] for v in batch.column("Scalars:scalars").to_pylist()]
        for seq, v in zip(seqs, values, strict=True):
            rows.setdefault(seq, []).append(v)
    return out


def serve(cfg: ServerConfig, policy) -> tuple[threading.Thread, threading.Event, list]:
    stop, code = threading.Event(), []
    t = threading.Thread(target=lambda: code.append(main(cfg, policy=policy, stop=stop)))
    t.start()
    return t, stop, code


def test_the_server_records_decoded_frames_bits_masks_and_latency(tmp_path):
    torch.manual_seed(0)
    policy = FlowPolicy(tiny_config(cameras=CAMS, n_layers=1, flow_steps=1, chunk_size=4)).eval()
    endpoint, path = session.loopback(), tmp_path / "server.rrd"
    cfg = ServerConfig(robot=ROBOT, cameras=CAMS, codec="hyperprior", rerun=str(path),
                       zenoh=zcfg(listen=(endpoint,)))
    thread, stop, code = serve(cfg, policy)
    encoders, reference = open_encoders("hyperprior", CAMS), open_decoders("hyperprior", CAMS)
    expected, actions = {}, []
    try:
        with session.open_session(zcfg(connect=(endpoint,))) as zs:
            deadline = time.monotonic() + 60
            while keys.Key(ROBOT, "alive", "server") not in session.alive_now(
                    zs, keys.all_liveliness(ROBOT), timeout=0.5):
                assert time.monotonic() < deadline and thread.is_alive(), "no server"
            sub = session.subscribe(zs, keys.actions(ROBOT), lambda m, k: actions.append(m),
                                    Metrics("test"))
            obs_pub = MessagePublisher(zs, keys.obs(ROBOT))
            pubs = {c: MessagePublisher(zs, keys.frame(ROBOT, c)) for c in CAMS}
            state = np.zeros(9, np.float32)
            for seq in range(N_OBS):
                obs_pub.put(wire.Obs(seq=seq, capture_ns=time.time_ns(), robot=ROBOT,
                                     task="lift", instruction="pick up the red cube",
                                     state=state, cameras=CAMS, height=SIZE, width=SIZE))
                for i, cam in enumerate(CAMS):
                    frame = encoders[cam].encode(synthetic_frame(SIZE, SIZE, t=seq, seed=i),
                                                 state)
                    pubs[cam].put(dataclasses.replace(frame, robot=ROBOT, camera=cam,
                                                      obs_seq=seq))
                    image = reference[cam].decode(frame, state)
                    bits, mask = bits_and_mask(reference[cam], (SIZE, SIZE))
                    expected[(cam, seq)] = (image, heat(bits), heat(mask, vmax=1.0),
                                            coded_bits(reference[cam]).sum(), frame)
                deadline = time.monotonic() + 30
                while len(actions) <= seq and time.monotonic() < deadline:
                    time.sleep(0.01)  # one at a time: the slot of size one keeps the newest
            sub.undeclare()
            obs_pub.close()
            for p in pubs.values():
                p.close()
    finally:
        stop.set()
        thread.join(timeout=30)
    assert code == [0] and [a.obs_seq for a in actions] == list(range(N_OBS))

    got = read_back(path)
    for (cam, seq), (image, bits, mask, bits_total, frame) in expected.items():
        np.testing.assert_array_equal(got[f"/server/{cam}/decoded"][seq][0], image)
        np.testing.assert_array_equal(got[f"/server/{cam}/bits"][seq][0], bits)
        np.testing.assert_array_equal(got[f"/server/{cam}/mask"][seq][0], mask)
        assert got[f"/server/{cam}/bpp"][seq][0] == 8.0 * frame.latent_bytes / SIZE**2
        # The bits image accounts for the y + z bytes, less z's and ANS's few words.
        assert 0.8 < bits_total / (8 * frame.latent_bytes) <= 1.0, (bits_total, frame.latent_bytes)
        assert got[f"/latency/server/decode_ms.{cam}"][seq][0] > 0
    for stage in ("policy_ms", "server_ms", "assemble_ms"):
        assert sorted(got[f"/latency/server/{stage}"]) == list(range(N_OBS))
