"""`sparc server --rerun`: the recording read back with rerun's own API.

A whole server (``tests/server/stream_peer.py``) serves a tiny policy on loopback;
the test publishes observations with frames encoded by the shipped hyperprior
codec, then opens the ``.rrd`` and checks the decoded frames, the bit-allocation
and mask images and the latency against what a second decoder computes from the
same frames.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from policy_fixtures import tiny_config
from stream_peer import ServerUnderTest, server_config

from codec.allocation import bits_and_mask, coded_bits
from codec.baselines.synthetic import synthetic_frame
from codec.streams import open_decoders, open_encoders
from server.policy.flow import FlowPolicy
from sparc_stream.recording import heat

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

SIZE, N_OBS = 64, 3
CAMS = ("agentview", "robot0_eye_in_hand")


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


def test_the_server_records_decoded_frames_bits_masks_and_latency(tmp_path):
    torch.manual_seed(0)
    policy = FlowPolicy(tiny_config(cameras=CAMS, n_layers=1, flow_steps=1, chunk_size=4)).eval()
    path = tmp_path / "server.rrd"
    cfg = server_config(cameras=CAMS, codec="hyperprior", rerun=str(path))
    encoders, reference = open_encoders("hyperprior", CAMS), open_decoders("hyperprior", CAMS)
    state, expected = np.zeros(9, np.float32), {}
    with ServerUnderTest(cfg, policy) as peer:
        for seq in range(N_OBS):  # one at a time: the policy's slot of size one keeps the newest
            frames = {cam: encoders[cam].encode(synthetic_frame(SIZE, SIZE, t=seq, seed=i), state)
                      for i, cam in enumerate(CAMS)}
            for cam, frame in frames.items():
                image = reference[cam].decode(frame, state)
                bits, mask = bits_and_mask(reference[cam], (SIZE, SIZE))
                expected[(cam, seq)] = (image, heat(bits), heat(mask, vmax=1.0),
                                        coded_bits(reference[cam]).sum(), frame)
            peer.send(seq, frames, state)
    assert peer.code == 0 and [a.obs_seq for a in peer.answers] == list(range(N_OBS))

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
