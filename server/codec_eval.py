"""`sparc eval-codec`: learned codecs offline, on held-out demo frames, through the policy.

    sparc eval-codec --model hyperprior --model codec/zoo/sparc-q2.safetensors \\
        --frames data/heldout_*.hdf5 --json results/eval_codec.json --plot results/eval_codec.png \\
        --maps results/bitmaps

Each demo is streamed as the robot sends it: one observation every ``--spacing``
control steps, all cameras, through the real stream encoder and decoder (real
entropy-coded bytes, the selector's memory carried frame to frame, a refresh
at each demo's start). Per model and camera: bytes of y + z as bpp, PSNR and
the share of latent entries masked. Through the frozen policy: its action loss
on the decoded frames against the same loss on the raw frames (same flow
noise), and the mean squared difference between the chunk it infers from the
decoded frames and from the raw ones (same seed). ``--maps`` saves, for the
first frames of each camera, raw | decoded | bits per latent position (summed
over channels) | share of channels kept — where the codec spends its bits.
"""

from __future__ import annotations

import argparse
import glob
import json
import logging
import pathlib
import sys
from typing import Any

import numpy as np

from server import DEFAULT_POLICY
from sparc_stream.config import ConfigError

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", action="append", default=[], required=True,
                        help="zoo name or .safetensors of a learned codec (repeatable)")
    parser.add_argument("--frames", nargs="+", required=True,
                        help="held-out demo files (seeds no training run saw)")
    parser.add_argument("--policy", default=str(DEFAULT_POLICY), help="policy checkpoint")
    parser.add_argument("--spacing", type=int, default=8,
                        help="control steps between the observations the stream sends")
    parser.add_argument("--max-demos", type=int, default=0, help="demos per file (0: all)")
    parser.add_argument("--maps", type=pathlib.Path, default=None,
                        help="write bit-allocation PNGs for a few frames here")
    parser.add_argument("--maps-per-camera", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=pathlib.Path, default=None)
    parser.add_argument("--plot", type=pathlib.Path, default=None)


def _demos(files: list[str], max_demos: int):
    from sparc_stream.dataset import iter_demos
    from sparc_stream.types import CAMERAS

    for f in files:
        for i, demo in enumerate(iter_demos(f, cameras=CAMERAS)):
            if max_demos and i >= max_demos:
                break
            yield demo


def _policy_figures(policy, raw: list[np.ndarray], decoded: list[np.ndarray], demo, t: int,
                    seed: int) -> tuple[float, float, float]:
    """Action loss on raw and on decoded frames (same noise), and the squared difference
    of the chunks inferred from each (same seed)."""
    import torch

    from sparc_stream.dataset import chunk_steps

    steps, valid = chunk_steps(np.array([t]), np.full(len(demo.actions), len(demo.actions)),
                               policy.chunk_size)
    state = torch.from_numpy(np.asarray(demo.state[t], np.float32))[None]
    ids = policy.tokenize([demo.instruction])
    out = []
    with torch.no_grad():
        for frames in (raw, decoded):
            images = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2)[None].float() / 255
            batch = {"images": images, "state": state, "instruction_ids": ids,
                     "actions": torch.from_numpy(np.asarray(demo.actions, np.float32)[steps]),
                     "action_mask": torch.from_numpy(valid)}
            loss = policy.action_loss(batch, generator=torch.Generator().manual_seed(seed))
            chunk = policy.sample(images, state, ids, torch.Generator().manual_seed(seed))
            out.append((float(loss), chunk))
    return out[0][0], out[1][0], float(((out[0][1] - out[1][1]) ** 2).mean())


def evaluate_model(name: str, policy, files: list[str], args) -> dict[str, Any]:
    from codec.allocation import coded_bits
    from codec.streams import open_decoders, open_encoders
    from codec.zoo import load

    loaded = load(name)
    model = loaded.model
    codec = "sparc" if model.selector is not None else "hyperprior"
    cams = tuple(policy.cameras)
    per_cam = {c: {"bpp": [], "psnr": [], "mask_ratio": []} for c in cams}
    figures: list[tuple[float, float, float]] = []
    maps: dict[str, list] = {c: [] for c in cams}
    mismatches = 0
    for e, demo in enumerate(_demos(files, args.max_demos)):
        encoders = open_encoders(codec, cams, weights=str(name))
        decoders = open_decoders(codec, cams, weights=str(name))
        memory = dict.fromkeys(cams)
        for t in range(0, len(demo.actions), args.spacing):
            state = np.asarray(demo.state[t], np.float32)
            raw, decoded = [], []
            for k, c in enumerate(cams):
                image = demo.images[c][t]
                frame = encoders[c].encode(image, state)
                out = decoders[c].decode(frame, state)
                # Where the bits went: the decoder's own coding state and symbols.
                bits, mask = coded_bits(decoders[c]), decoders[c].last_state.mask
                # The encoder side's reconstruction, with the memory the stream carries:
                # what the decoder must have produced, bit for bit.
                own, cs = model.reconstruct(image, memory[c], state, k)
                mismatches += int(not np.array_equal(out, own))
                memory[c] = cs.u.unsqueeze(1)
                h, w = image.shape[:2]
                per_cam[c]["bpp"].append(8.0 * frame.latent_bytes / (h * w))
                mse = float(np.mean((out.astype(np.float64) - image) ** 2))
                per_cam[c]["psnr"].append(10 * np.log10(255.0**2 / max(mse, 1e-10)))
                per_cam[c]["mask_ratio"].append(1.0 - float(mask.mean()))
                if t > 0 and len(maps[c]) < args.maps_per_camera:
                    maps[c].append((image, out, bits.sum(0), mask.mean(0)))
                raw.append(image)
                decoded.append(out)
            figures.append(_policy_figures(policy, raw, decoded, demo, t, seed=1000 * e + t))
    raw_loss, loss, chunk_mse = (float(np.mean(v)) for v in zip(*figures, strict=True))
    result = {
        "model": str(name), "model_id": loaded.model_id, "weights_hash": loaded.weights_hash,
        "selector_trained": bool(loaded.manifest.get("selector_trained", False)),
        "observations": len(figures),
        "bpp_per_camera": {c: float(np.mean(v["bpp"])) for c, v in per_cam.items()},
        "psnr_per_camera": {c: float(np.mean(v["psnr"])) for c, v in per_cam.items()},
        "mask_ratio_per_camera": {c: float(np.mean(v["mask_ratio"]))
                                  for c, v in per_cam.items()},
        "action_loss": loss, "action_loss_raw": raw_loss, "chunk_mse": chunk_mse,
        "decode_mismatches": mismatches,
    }
    result["bpp"] = float(np.mean(list(result["bpp_per_camera"].values())))
    result["action_distortion"] = loss - raw_loss
    if args.maps:
        _save_maps(args.maps, loaded.model_id, maps)
    return result


def _save_maps(directory: pathlib.Path, model_id: str, maps: dict[str, list]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    for cam, items in maps.items():
        for i, (raw, out, bits, kept) in enumerate(items):
            fig, axes = plt.subplots(1, 4, figsize=(12, 3.2))
            axes[0].imshow(raw)
            axes[0].set_title("raw")
            axes[1].imshow(out)
            axes[1].set_title("decoded")
            im = axes[2].imshow(bits, cmap="magma")
            axes[2].set_title(f"bits per position ({bits.sum():.0f} total)")
            fig.colorbar(im, ax=axes[2], fraction=0.046)
            im = axes[3].imshow(kept, cmap="viridis", vmin=0, vmax=1)
            axes[3].set_title("share of channels sent")
            fig.colorbar(im, ax=axes[3], fraction=0.046)
            for ax in axes:
                ax.axis("off")
            fig.suptitle(f"{model_id} · {cam}")
            fig.tight_layout()
            fig.savefig(directory / f"{model_id}_{cam}_{i}.png", dpi=90)
            plt.close(fig)


def _plot(results: list[dict[str, Any]], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for r in results:
        label = r["model_id"]
        axes[0].scatter(r["bpp"], r["action_distortion"], label=label)
        axes[1].scatter(r["bpp"], r["chunk_mse"], label=label)
    axes[0].set_ylabel("action loss, decoded - raw")
    axes[1].set_ylabel("chunk MSE, decoded vs raw")
    for ax in axes:
        ax.set_xlabel("bpp (y + z, mean over cameras)")
        ax.set_xscale("log")
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    import torch

    from server.policy import load_policy

    if args.spacing < 1:
        raise ConfigError("--spacing must be positive")
    files = [m for pat in args.frames for m in (sorted(glob.glob(pat)) or [pat])]
    missing = [f for f in files if not pathlib.Path(f).exists()]
    if missing:
        raise ConfigError(f"--frames: no such file(s) {missing}; `sparc record` makes them")
    torch.set_num_threads(max(1, args.threads))
    policy = load_policy(args.policy)
    results = []
    for name in args.model:
        r = evaluate_model(name, policy, files, args)
        results.append(r)
        print(f"{r['model_id']:<56} bpp {r['bpp']:.4f} ("
              + "/".join(f"{v:.3f}" for v in r["bpp_per_camera"].values())
              + f")  mask {np.mean(list(r['mask_ratio_per_camera'].values())):.2f}"
              f"  dist {r['action_distortion']:+.4f}  chunk {r['chunk_mse']:.4f}", flush=True)
    report = {"policy": str(args.policy), "policy_weights_hash": policy.weights_hash,
              "frames": files, "spacing": args.spacing,
              "argv": [pathlib.Path(sys.argv[0]).name, *sys.argv[1:]], "models": results}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    if args.plot:
        _plot(results, args.plot)
    return 0
