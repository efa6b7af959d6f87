"""Classical baseline codecs behind the stream interface (paper §5's comparison rows).

Registered by stable name; this module stays import-light (no OpenCV, no PyAV):
the registry imports the codec module only when a codec is made.

- ``raw``: uncompressed RGB bytes.
- ``png`` (``compression`` 0-9), ``jpeg`` (``quality`` 1-100), ``webp`` (``quality``
  1-100), ``jp2`` (JPEG 2000, ``rate_x1000`` 1-1000): OpenCV, stateless.
- ``h264``/``h265``: libx264/libx265 through PyAV, low delay (zerolatency, no
  B-frames, one packet per frame in, one picture per packet out), ``crf`` or
  ``bitrate``, ``gop``; stateful, a lost frame needs a key frame.
"""

from codec.registry import register

_IMAGE = "codec.baselines.image"
_VIDEO = "codec.baselines.video"

register("raw", f"{_IMAGE}:RawEncoder:RawDecoder")
register("png", f"{_IMAGE}:PngEncoder:PngDecoder")
register("jpeg", f"{_IMAGE}:JpegEncoder:JpegDecoder")
register("webp", f"{_IMAGE}:WebpEncoder:WebpDecoder")
register("jp2", f"{_IMAGE}:Jp2Encoder:Jp2Decoder")
register("h264", f"{_VIDEO}:H264Encoder:H264Decoder")
register("h265", f"{_VIDEO}:H265Encoder:H265Decoder")
