"""Picture sizes read from a payload's own headers, before any decoder allocates a pixel.

A frame's header says its size, but the decoder allocates what the bitstream says:
a few-KB JPEG whose SOF claims 60000x60000 makes OpenCV raise (or, under its
pixel guard, allocate gigabytes). So each decoder reads the size its bitstream
declares here first and refuses a payload that does not declare exactly the
frame's size. Every reader is strict: what it cannot parse is a
:class:`~codec.api.CorruptPayload`, never a guess.

* JPEG: the first SOFn marker segment (markers walked by their lengths).
* PNG: the IHDR chunk (the first chunk, as the format requires).
* WebP: the VP8 / VP8L frame header or the VP8X canvas (animations refused).
* JPEG 2000: the SIZ marker of the codestream (JP2 boxes walked to ``jp2c``).
* H.264 / H.265: every sequence parameter set in an Annex B access unit, with its
  cropping window; the coded size may exceed the cropped one by under one
  macroblock (H.264) or coding block (H.265).
"""

from __future__ import annotations

import struct

from codec.api import CorruptPayload

_JPEG_SOF = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE,
                       0xCF})
_JPEG_STANDALONE = frozenset({0x01, *range(0xD0, 0xD8)})
_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_JP2_SIG = b"\x00\x00\x00\x0cjP  \r\n\x87\n"
_J2K_SOC_SIZ = b"\xff\x4f\xff\x51"


def _u16be(data: bytes, at: int, what: str) -> int:
    if at + 2 > len(data):
        raise CorruptPayload(f"{what}: truncated header")
    return struct.unpack_from(">H", data, at)[0]


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(height, width) from the first SOF segment of a JPEG."""
    if data[:3] != b"\xff\xd8\xff":
        raise CorruptPayload("jpeg: payload does not start with SOI")
    pos = 2
    while pos < len(data):
        if data[pos] != 0xFF:
            raise CorruptPayload(f"jpeg: byte {pos} is not a marker")
        while pos < len(data) and data[pos] == 0xFF:  # fill bytes
            pos += 1
        if pos >= len(data):
            break
        marker, pos = data[pos], pos + 1
        if marker in _JPEG_STANDALONE:
            continue
        if marker in (0xD8, 0xD9, 0xDA):
            raise CorruptPayload(f"jpeg: marker {marker:#04x} before any SOF")
        length = _u16be(data, pos, "jpeg")
        if length < 2:
            raise CorruptPayload(f"jpeg: segment length {length}")
        if marker in _JPEG_SOF:
            if length < 8 or pos + 8 > len(data):
                raise CorruptPayload("jpeg: truncated SOF")
            height, width = struct.unpack_from(">HH", data, pos + 3)
            if not 1 <= data[pos + 7] <= 4:
                raise CorruptPayload(f"jpeg: {data[pos + 7]} components")
            return height, width
        pos += length
    raise CorruptPayload("jpeg: no SOF marker")


def png_size(data: bytes) -> tuple[int, int]:
    if data[:8] != _PNG_SIG or data[12:16] != b"IHDR" or len(data) < 33:
        raise CorruptPayload("png: no PNG signature and IHDR chunk")
    width, height = struct.unpack_from(">II", data, 16)
    return height, width


def webp_size(data: bytes) -> tuple[int, int]:
    if data[:4] != b"RIFF" or data[8:12] != b"WEBP" or len(data) < 30:
        raise CorruptPayload("webp: no RIFF/WEBP header")
    kind = data[12:16]
    if kind == b"VP8 ":
        if data[23:26] != b"\x9d\x01\x2a":
            raise CorruptPayload("webp: VP8 chunk without a key frame start code")
        width, height = struct.unpack_from("<HH", data, 26)
        return height & 0x3FFF, width & 0x3FFF
    if kind == b"VP8L":
        if data[20] != 0x2F:
            raise CorruptPayload("webp: VP8L chunk without its signature")
        bits = struct.unpack_from("<I", data, 21)[0]
        return ((bits >> 14) & 0x3FFF) + 1, (bits & 0x3FFF) + 1
    if kind == b"VP8X":
        if data[20] & 0x02:
            raise CorruptPayload("webp: animated WebP is not a camera frame")
        width = int.from_bytes(data[24:27], "little") + 1
        height = int.from_bytes(data[27:30], "little") + 1
        return height, width
    raise CorruptPayload(f"webp: unknown first chunk {kind!r}")


def jp2_size(data: bytes) -> tuple[int, int]:
    """(height, width) from the SIZ marker: what OpenJPEG allocates, not the ihdr box."""
    stream = _jp2_codestream(data) if data[:12] == _JP2_SIG else data
    if stream[:4] != _J2K_SOC_SIZ or len(stream) < 4 + 38:
        raise CorruptPayload("jp2: no SOC/SIZ at the start of the codestream")
    xsiz, ysiz, x0, y0, xt, yt, xt0, yt0 = struct.unpack_from(">8I", stream, 8)
    components = struct.unpack_from(">H", stream, 40)[0]
    if not (x0 < xsiz and y0 < ysiz and xt and yt and 1 <= components <= 4):
        raise CorruptPayload("jp2: SIZ holds an empty image, an empty tile or "
                             f"{components} components")
    if len(stream) < 42 + 3 * components or any(
            stream[43 + 3 * c] != 1 or stream[44 + 3 * c] != 1 for c in range(components)):
        raise CorruptPayload("jp2: subsampled or truncated component list")
    return ysiz - y0, xsiz - x0


def _jp2_codestream(data: bytes) -> bytes:
    pos = 0
    while pos + 8 <= len(data):
        length, kind = struct.unpack_from(">I4s", data, pos)
        header = 8
        if length == 1:
            if pos + 16 > len(data):
                break
            length, header = struct.unpack_from(">Q", data, pos + 8)[0], 16
        elif length == 0:
            length = len(data) - pos
        if length < header:
            raise CorruptPayload(f"jp2: box {kind!r} of length {length}")
        if kind == b"jp2c":
            return data[pos + header: pos + length]
        pos += length
    raise CorruptPayload("jp2: no jp2c codestream box")


# ---------------------------------------------------------------- H.264 / H.265


class _Bits:
    """An RBSP bit reader (emulation prevention removed); reads past the end raise."""

    def __init__(self, rbsp: bytes) -> None:
        self.data, self.pos = rbsp, 0

    def u(self, n: int) -> int:
        v = 0
        for _ in range(n):
            byte = self.pos >> 3
            if byte >= len(self.data):
                raise CorruptPayload("parameter set truncated")
            v = (v << 1) | ((self.data[byte] >> (7 - (self.pos & 7))) & 1)
            self.pos += 1
        return v

    def ue(self) -> int:
        zeros = 0
        while self.u(1) == 0:
            zeros += 1
            if zeros > 31:
                raise CorruptPayload("parameter set holds an over-long Exp-Golomb code")
        return (1 << zeros) - 1 + self.u(zeros)

    def se(self) -> int:
        k = self.ue()
        return (k + 1) // 2 if k & 1 else -(k // 2)


def nal_units(annexb: bytes) -> list[bytes]:
    """The NAL units of an Annex B byte stream (start codes removed)."""
    starts, i = [], annexb.find(b"\x00\x00\x01")
    while i >= 0:
        starts.append(i + 3)
        i = annexb.find(b"\x00\x00\x01", i + 3)
    return [annexb[s: (starts[k + 1] - 3 if k + 1 < len(starts) else len(annexb))]
            for k, s in enumerate(starts)]


def _rbsp(nal: bytes) -> bytes:
    return nal.replace(b"\x00\x00\x03", b"\x00\x00")


# 4:2:0 / 4:2:2 / 4:4:4 by chroma_format_idc: (SubWidthC, SubHeightC); 0 is monochrome.
_SUB = {0: (1, 1), 1: (2, 2), 2: (2, 1), 3: (1, 1)}
_HIGH_PROFILES = frozenset({100, 110, 122, 244, 44, 83, 86, 118, 128, 138, 139, 134, 135})


def _h264_sps(b: _Bits) -> tuple[int, int]:
    profile = b.u(8)
    b.u(16)  # constraint flags, level_idc
    b.ue()  # seq_parameter_set_id
    chroma = 1
    if profile in _HIGH_PROFILES:
        chroma = b.ue()
        if chroma > 3:
            raise CorruptPayload(f"h264: chroma_format_idc {chroma}")
        if chroma == 3 and b.u(1):
            chroma = 0  # separate colour planes: cropped like monochrome
        b.ue(), b.ue()  # bit depths
        b.u(1)
        if b.u(1):  # seq_scaling_matrix_present_flag
            for i in range(12 if chroma == 3 else 8):
                if b.u(1):
                    last = nxt = 8
                    for _ in range(16 if i < 6 else 64):
                        if nxt:
                            nxt = (last + b.se()) % 256
                        last = nxt or last
    b.ue()  # log2_max_frame_num_minus4
    poc_type = b.ue()
    if poc_type == 0:
        b.ue()
    elif poc_type == 1:
        b.u(1), b.se(), b.se()
        for _ in range(b.ue()):
            b.se()
    b.ue(), b.u(1)  # max_num_ref_frames, gaps_in_frame_num_allowed
    mbs_w, map_h = b.ue() + 1, b.ue() + 1
    frame_mbs_only = b.u(1)
    if not frame_mbs_only:
        b.u(1)
    b.u(1)
    coded_w, coded_h = 16 * mbs_w, 16 * map_h * (2 - frame_mbs_only)
    crop = (b.ue(), b.ue(), b.ue(), b.ue()) if b.u(1) else (0, 0, 0, 0)
    sub_w, sub_h = _SUB[chroma]
    unit_y = sub_h * (2 - frame_mbs_only)
    w, h = coded_w - sub_w * (crop[0] + crop[1]), coded_h - unit_y * (crop[2] + crop[3])
    if not (0 < w and coded_w - w < 16 and 0 < h and coded_h - h < 32):
        raise CorruptPayload(f"h264: SPS crops {coded_w}x{coded_h} to {w}x{h}")
    return h, w


def _hevc_sps(b: _Bits) -> tuple[int, int]:
    b.u(4)  # sps_video_parameter_set_id
    sub_layers = b.u(3)
    b.u(1)
    b.u(96)  # general profile_tier_level
    flags = [(b.u(1), b.u(1)) for _ in range(sub_layers)]
    if sub_layers:
        b.u(2 * (8 - sub_layers))
    for profile_present, level_present in flags:
        b.u(88 * profile_present + 8 * level_present)
    b.ue()  # sps_seq_parameter_set_id
    chroma = b.ue()
    if chroma > 3:
        raise CorruptPayload(f"h265: chroma_format_idc {chroma}")
    if chroma == 3 and b.u(1):
        chroma = 0
    coded_w, coded_h = b.ue(), b.ue()
    crop = (b.ue(), b.ue(), b.ue(), b.ue()) if b.u(1) else (0, 0, 0, 0)
    sub_w, sub_h = _SUB[chroma]
    w, h = coded_w - sub_w * (crop[0] + crop[1]), coded_h - sub_h * (crop[2] + crop[3])
    if not (0 < w and coded_w - w < 64 and 0 < h and coded_h - h < 64):
        raise CorruptPayload(f"h265: SPS crops {coded_w}x{coded_h} to {w}x{h}")
    return h, w


def h264_sizes(annexb: bytes) -> list[tuple[int, int]]:
    """(height, width) of every SPS (NAL type 7) in an H.264 access unit."""
    return [_h264_sps(_Bits(_rbsp(n[1:]))) for n in nal_units(annexb) if n and n[0] & 0x1F == 7]


def hevc_sizes(annexb: bytes) -> list[tuple[int, int]]:
    """(height, width) of every SPS (NAL type 33) in an H.265 access unit."""
    return [_hevc_sps(_Bits(_rbsp(n[2:]))) for n in nal_units(annexb)
            if len(n) >= 2 and (n[0] >> 1) & 0x3F == 33]
