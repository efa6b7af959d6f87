"""Low-delay H.264 / H.265 baselines through PyAV (libx264 / libx265).

Low delay means: ``tune=zerolatency``, no B-frames, no lookahead, one encoder
thread, so every frame in gives exactly one packet out and every packet gives
exactly one picture back; both ends check it and fail loudly otherwise.

The stream is stateful: a P-frame depends on the previous frame (``depends_on =
(seq - 1,)``), a key frame (IDR) is a refresh. ``request_refresh()`` forces the
next frame to be an IDR. A decoder that missed a frame raises ``StreamGap`` on
every later P-frame until a key frame arrives; after a decode failure it throws
its state away and waits for a key frame too.

The decoder's state after a frame is a function of the bitstream since the last
key frame, so ``state_checksum`` is a CRC32 chained over those payloads. FFmpeg
conceals many bitstream errors instead of reporting them (a truncated HEVC slice
decodes to a plausible, wrong picture), so the decoder checks the chain before
decoding: a damaged key frame raises ``CorruptPayload``, a damaged P-frame or a
diverged state ``StateMismatch``. It costs header bits, not payload bytes.
"""

from __future__ import annotations

import logging
import time
import zlib
from fractions import Fraction
from typing import NoReturn

import av
import numpy as np

from codec.api import (
    CorruptPayload,
    InputError,
    StateMismatch,
    StreamDecoder,
    StreamEncoder,
    check_image,
)
from codec.baselines import headers
from codec.baselines.common import BadOption, classical_frame, int_option, ms_since
from sparc_stream.wire import Frame

logger = logging.getLogger(__name__)

PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower",
           "veryslow", "placebo")
_H264_SEI = 6


def strip_h264_sei(annexb: bytes) -> bytes:
    """Drop SEI NAL units from an Annex B H.264 access unit.

    x264 writes a ~600-byte SEI with its version and options into the first
    packet and offers no switch to turn it off; it carries nothing a decoder
    needs and would triple a 128x128 key frame. Splitting on 00 00 01 is safe:
    emulation prevention keeps start codes out of NAL payloads.
    """
    starts = []
    i = annexb.find(b"\x00\x00\x01")
    while i >= 0:
        starts.append(i)
        i = annexb.find(b"\x00\x00\x01", i + 3)
    if not starts:
        return annexb
    kept = [annexb[: starts[0]]]
    for k, s in enumerate(starts):
        end = starts[k + 1] if k + 1 < len(starts) else len(annexb)
        if s + 3 < end and annexb[s + 3] & 0x1F == _H264_SEI:
            continue
        kept.append(annexb[s:end])
    return b"".join(kept)


class _VideoEncoder(StreamEncoder):
    """One libx264/libx265 encoder session per stream, opened at the first frame's size.

    ``crf`` (0-51) or ``bitrate`` (bit/s, averaged over ``fps`` frames a second),
    ``gop`` (frames between IDRs; the encoder may add one at a scene cut),
    ``preset`` (x264/x265 speed preset).
    """

    lib = ""
    default_crf = 23

    def __init__(self, crf: int | None = None, bitrate: int | None = None, gop: int = 30,
                 preset: str = "veryfast", fps: int = 20) -> None:
        super().__init__()
        name = self.codec_id
        if crf is not None and bitrate is not None:
            raise BadOption(f"{name}: give crf or bitrate, not both")
        # Exactly one rate control: constant quality (crf) unless a bitrate is given.
        self.bitrate = None if bitrate is None else int_option(name, "bitrate", bitrate, 1_000,
                                                               100_000_000)
        self.crf = None if bitrate is not None else int_option(
            name, "crf", self.default_crf if crf is None else crf, 0, 51)
        self.gop = int_option(name, "gop", gop, 1, 10_000)
        self.fps = int_option(name, "fps", fps, 1, 1_000)
        if preset not in PRESETS:
            raise BadOption(f"{name}: preset {preset!r} is not one of {', '.join(PRESETS)}")
        self.preset = preset
        self._ctx: av.VideoCodecContext | None = None
        self._size: tuple[int, int] | None = None
        self._chain = 0  # CRC32 of the payloads since the last key frame

    def _options(self) -> dict[str, str]:
        opts = {"tune": "zerolatency", "preset": self.preset, "forced-idr": "1"}
        if self.crf is not None:
            opts["crf"] = str(self.crf)
        return opts

    def _open(self, height: int, width: int) -> av.VideoCodecContext:
        ctx = av.CodecContext.create(self.lib, "w")
        ctx.width, ctx.height = width, height
        ctx.pix_fmt = "yuv420p"
        ctx.time_base = Fraction(1, self.fps)
        ctx.framerate = Fraction(self.fps)
        ctx.gop_size = self.gop
        ctx.max_b_frames = 0
        ctx.thread_count = 1
        if self.bitrate is not None:
            ctx.bit_rate = self.bitrate
        ctx.options = self._options()
        try:
            ctx.open()
        except av.error.FFmpegError as e:
            raise InputError(f"{self.codec_id}: {self.lib} cannot open a {height}x{width} "
                             f"stream: {e}") from e
        return ctx

    def encode(self, image: np.ndarray, state: np.ndarray | None = None) -> Frame:
        # yuv420p halves the chroma planes, so both sides must be even.
        image = check_image(image, multiple=2)
        h, w = image.shape[:2]
        if self._ctx is None or self._size != (h, w):
            # A new size needs a new encoder session, which starts with a key frame.
            self._ctx, self._size = self._open(h, w), (h, w)
            self.request_refresh()
        seq, refresh = self._next()
        t0 = time.perf_counter()
        picture = av.VideoFrame.from_ndarray(image, format="rgb24").reformat(format="yuv420p")
        picture.pts = seq
        if refresh:
            picture.pict_type = av.video.frame.PictureType.I
        t1 = time.perf_counter()
        packets = self._ctx.encode(picture)
        if len(packets) != 1:
            raise RuntimeError(f"{self.codec_id}: {len(packets)} packets for frame {seq}; the "
                               "low-delay configuration must give exactly one")
        packet = packets[0]
        key = bool(packet.is_keyframe)
        if refresh and not key:
            raise RuntimeError(f"{self.codec_id}: forced a key frame at {seq}, got a P-frame")
        payload = self._clean(bytes(packet))
        timings = {"convert_ms": (t1 - t0) * 1e3, "encode_ms": ms_since(t1)}
        self._chain = zlib.crc32(payload, 0 if key else self._chain)
        return classical_frame(self.codec_id, h, w, seq, key, () if key else (seq - 1,),
                               payload, timings, state_checksum=self._chain)

    def _clean(self, payload: bytes) -> bytes:
        return payload


class _VideoDecoder(StreamDecoder):
    """One FFmpeg decoder session per stream, single-threaded so it holds no frame back."""

    decoder_name = ""
    sps_sizes = staticmethod(headers.h264_sizes)  # what each SPS in a packet declares

    def __init__(self) -> None:
        super().__init__()
        self.last_timings: dict[str, float] = {}
        self._ctx = self._new_context()
        self._chain = 0

    def _new_context(self) -> av.VideoCodecContext:
        ctx = av.CodecContext.create(self.decoder_name, "r")
        ctx.thread_count = 1  # frame threading would delay output by a frame per thread
        # Report bitstream errors instead of concealing them into a plausible picture.
        ctx.options = {"err_detect": "explode"}
        return ctx

    def reset(self) -> None:
        super().reset()
        self._ctx = self._new_context()
        self._chain = 0

    def decode(self, frame: Frame, state: np.ndarray | None = None) -> np.ndarray:
        self.check_frame(frame)
        chain = self._check_chain(frame)
        self._check_size(frame)
        t0 = time.perf_counter()
        try:
            pictures = self._ctx.decode(av.Packet(frame.payload))
        except av.error.FFmpegError as e:
            self._corrupt(frame, f"the decoder rejected it: {e}")
        if len(pictures) != 1:
            self._corrupt(frame, f"it gave {len(pictures)} pictures, expected exactly one")
        picture = pictures[0]
        if frame.refresh and not picture.key_frame:
            self._corrupt(frame, "the header says key frame, the bitstream does not")
        if (picture.height, picture.width) != (frame.height, frame.width):
            self._corrupt(frame, f"it is {picture.height}x{picture.width}, the header says "
                                 f"{frame.height}x{frame.width}")
        t1 = time.perf_counter()
        rgb = picture.to_ndarray(format="rgb24")
        self.last_timings = {"decode_ms": (t1 - t0) * 1e3, "convert_ms": ms_since(t1)}
        self._last_seq, self._chain = frame.seq, chain
        return rgb

    def _check_chain(self, frame: Frame) -> int:
        chain = zlib.crc32(frame.payload, 0 if frame.refresh else self._chain)
        if chain == frame.state_checksum:
            return chain
        self.reset()
        if frame.refresh:
            raise CorruptPayload(f"{self.codec_id}: key frame {frame.seq} "
                                 f"({len(frame.payload)} bytes) fails its checksum")
        raise StateMismatch(f"{self.codec_id}: frame {frame.seq} checksum {chain:#010x} != "
                            f"{frame.state_checksum:#010x}: payload damaged or decoder state "
                            "diverged; a key frame is needed")

    def _check_size(self, frame: Frame) -> None:
        # A parameter set sizes the decoder's picture buffers: read it before FFmpeg does.
        try:
            sizes = self.sps_sizes(frame.payload)
        except CorruptPayload as e:
            self._corrupt(frame, str(e))
        for h, w in sizes:
            if (h, w) != (frame.height, frame.width):
                self._corrupt(frame, f"its parameter set declares {h}x{w}, the header says "
                                     f"{frame.height}x{frame.width}")

    def _corrupt(self, frame: Frame, why: str) -> NoReturn:
        # The reference pictures are now unknown: forget them so the next P-frame
        # raises StreamGap (and a refresh is asked for) instead of decoding garbage.
        self.reset()
        raise CorruptPayload(f"{self.codec_id}: frame {frame.seq} ({len(frame.payload)} bytes) "
                             f"does not decode: {why}")


class H264Encoder(_VideoEncoder):
    """libx264 (default crf 23); SEI units are stripped from its packets."""

    codec_id = "h264"
    lib = "libx264"
    default_crf = 23

    def _clean(self, payload: bytes) -> bytes:
        return strip_h264_sei(payload)


class H264Decoder(_VideoDecoder):
    codec_id = "h264"
    decoder_name = "h264"


class H265Encoder(_VideoEncoder):
    """libx265 (default crf 28)."""

    codec_id = "h265"
    lib = "libx265"
    default_crf = 28

    def _options(self) -> dict[str, str]:
        opts = super()._options()
        # info=0: no SEI with the encoder's options (~2 KB on the first frame);
        # open-gop=0: GOP boundaries are IDRs, not CRAs; one thread, no pool: no frame delay.
        opts["x265-params"] = "log-level=error:info=0:open-gop=0:frame-threads=1:pools=none"
        return opts


class H265Decoder(_VideoDecoder):
    codec_id = "h265"
    decoder_name = "hevc"
    sps_sizes = staticmethod(headers.hevc_sizes)
