"""Image decoding with every size bounded BEFORE any pixel is allocated.

1. The format is sniffed from the magic bytes; only :data:`FORMATS` are accepted. A recognised image
   format outside that list (Radiance HDR, OpenEXR, GIF, PNM, JPEG 2000, ...; :data:`REFUSED_SIGNATURES`)
   is :class:`UnsupportedImageFormat` (415 / INVALID_ARGUMENT); unrecognised bytes are
   :class:`ImageDecodeError` (400). Neither reaches a decoder.
2. Width and height are read from the file header by the small parsers below (no decoder involved,
   so a decompression bomb costs the bytes it was sent in, nothing more): a header that cannot be
   read is :class:`ImageDecodeError`, one over ``max_pixels`` (or a side over :data:`MAX_SIDE`) is
   :class:`ImageTooLarge`.
3. Only then OpenCV decodes. Its own pixel limit (``OPENCV_IO_MAX_IMAGE_PIXELS``, read once when cv2
   loads; ``crt6d serve`` sets it to ``--max-image-pixels`` before that, this module sets a default if
   nobody did) is the second wall, and the decoded size is checked once more.
"""

from __future__ import annotations

import base64
import binascii

import os
import struct

# must precede the first ``import cv2`` of the process to take effect (OpenCV reads it at load time)
DEFAULT_OPENCV_MAX_PIXELS = 1 << 26  # 67 Mpx
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(DEFAULT_OPENCV_MAX_PIXELS))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from crt6d.service.errors import ImageDecodeError, ImageTooLarge, UnsupportedImageFormat  # noqa: E402
from crt6d.service.schemas import ImageInput  # noqa: E402

FORMATS = ("png", "jpeg", "webp", "bmp", "tiff")
FORMAT_NAMES = "PNG, JPEG, WebP, BMP, TIFF"
MAX_SIDE = 1 << 16  # no accepted image is wider or taller than this, whatever the pixel limit


def sniff_format(data: bytes) -> str | None:
    """The allow-listed format of ``data`` from its magic bytes, or None."""
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if data.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    if len(data) >= 12 and data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    if data.startswith(b"BM"):
        return "bmp"
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        return "tiff"
    return None


class _Short(Exception):
    pass


def _u(fmt: str, data: bytes, offset: int):
    size = struct.calcsize(fmt)
    if offset < 0 or offset + size > len(data):
        raise _Short
    return struct.unpack_from(fmt, data, offset)


def _png_size(d: bytes) -> tuple[int, int]:
    if d[12:16] != b"IHDR":
        raise _Short
    return _u(">II", d, 16)


_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_size(d: bytes) -> tuple[int, int]:
    i = 2
    n = len(d)
    while i < n:
        if d[i] != 0xFF:
            raise _Short  # not a marker where one must be
        while i < n and d[i] == 0xFF:  # fill bytes
            i += 1
        if i >= n:
            break
        marker = d[i]
        i += 1
        if marker == 0xD8 or marker == 0x01 or 0xD0 <= marker <= 0xD7:
            continue
        if marker == 0xD9:
            break
        (length,) = _u(">H", d, i)
        if length < 2:
            raise _Short
        if marker in _JPEG_SOF:
            h, w = _u(">HH", d, i + 3)
            return w, h
        i += length
    raise _Short


def _webp_size(d: bytes) -> tuple[int, int]:
    chunk = d[12:16]
    if chunk == b"VP8 ":
        if d[23:26] != b"\x9d\x01\x2a":
            raise _Short
        w, h = _u("<HH", d, 26)
        return w & 0x3FFF, h & 0x3FFF
    if chunk == b"VP8L":
        if d[20:21] != b"\x2f":
            raise _Short
        (bits,) = _u("<I", d, 21)
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X":
        b = d[24:30]
        if len(b) < 6:
            raise _Short
        return int.from_bytes(b[0:3], "little") + 1, int.from_bytes(b[3:6], "little") + 1
    raise _Short


def _bmp_size(d: bytes) -> tuple[int, int]:
    (header,) = _u("<I", d, 14)
    if header == 12:  # OS/2 BITMAPCOREHEADER
        return _u("<HH", d, 18)
    w, h = _u("<ii", d, 18)
    return abs(w), abs(h)


def _tiff_size(d: bytes) -> tuple[int, int]:
    e = "<" if d[:2] == b"II" else ">"
    (ifd,) = _u(e + "I", d, 4)
    (count,) = _u(e + "H", d, ifd)
    size: dict[int, int] = {}
    for k in range(min(count, 4096)):
        tag, typ, n = _u(e + "HHI", d, ifd + 2 + 12 * k)
        if tag in (256, 257) and n == 1:
            if typ == 3:
                (size[tag],) = _u(e + "H", d, ifd + 2 + 12 * k + 8)
            elif typ == 4:
                (size[tag],) = _u(e + "I", d, ifd + 2 + 12 * k + 8)
    if 256 not in size or 257 not in size:
        raise _Short
    return size[256], size[257]


_PARSERS = {"png": _png_size, "jpeg": _jpeg_size, "webp": _webp_size, "bmp": _bmp_size, "tiff": _tiff_size}


#: image formats that are recognised but refused (415): OpenCV or Pillow could read some of them, but
#: they are outside the allow-list (float HDR formats, multi-frame and legacy formats)
REFUSED_SIGNATURES = {
    b"#?RADIANCE": "Radiance HDR", b"#?RGBE": "Radiance HDR", b"v/1\x01": "OpenEXR", b"GIF87a": "GIF",
    b"GIF89a": "GIF", b"\x00\x00\x00\x0cjP  ": "JPEG 2000", b"\xff\x4f\xff\x51": "JPEG 2000",
    b"\x59\xa6\x6a\x95": "Sun raster", b"II+\x00": "BigTIFF", b"MM\x00+": "BigTIFF", b"8BPS": "PSD",
    b"\x00\x00\x01\x00": "ICO", b"qoif": "QOI", b"\xff\x0a": "JPEG XL", b"\x00\x00\x00\x0cJXL ": "JPEG XL",
    b"DDS ": "DDS", b"\x76\x2f\x31\x01": "OpenEXR", b"gimp xcf": "XCF",
}


def _refused_format(data: bytes) -> str | None:
    for sig, name in REFUSED_SIGNATURES.items():
        if data.startswith(sig):
            return name
    if len(data) >= 2 and data[0:1] == b"P" and data[1:2] in b"1234567F" and data[1:2] != b"":
        return "PNM / PFM"
    if len(data) >= 12 and data[4:8] == b"ftyp" and data[8:12] in (b"avif", b"avis", b"heic", b"heix", b"mif1"):
        return "AVIF / HEIF"
    return None


def header_size(data: bytes) -> tuple[str, int, int]:
    """(format, width, height) from the header alone; raises the service errors described above."""
    fmt = sniff_format(data)
    if fmt is None:
        other = _refused_format(data)
        if other is not None:
            raise UnsupportedImageFormat(f"{other} images are not accepted, only {FORMAT_NAMES}", field="image")
        raise ImageDecodeError(f"bytes are not an image in a known format ({FORMAT_NAMES})", field="image")
    try:
        w, h = _PARSERS[fmt](data)
    except (_Short, struct.error):
        raise ImageDecodeError(f"{fmt.upper()} header is truncated or malformed", field="image") from None
    return fmt, int(w), int(h)


def check_size(w: int, h: int, max_pixels: int, what: str = "") -> None:
    if w <= 0 or h <= 0:
        raise ImageDecodeError(f"{what}image size must be positive, got {w}x{h}", field="image")
    if w > MAX_SIDE or h > MAX_SIDE or w * h > max_pixels:
        raise ImageTooLarge(
            f"{what}{w}x{h} = {w * h} pixels exceeds the limit of {max_pixels} (and {MAX_SIDE} per side)",
            field="image",
        )


def decode_image(image: ImageInput, *, max_bytes: int, max_pixels: int) -> np.ndarray:
    """ImageInput -> HxWx3 uint8 RGB. Raises ImageDecodeError / ImageTooLarge / UnsupportedImageFormat
    naming the field ``image``; allocates pixels only for an image that passed every limit."""
    if image.raw_rgb is not None:
        w, h = int(image.raw_width), int(image.raw_height)
        check_size(w, h, max_pixels, "raw ")
        if len(image.raw_rgb) != w * h * 3:
            raise ImageDecodeError(
                f"raw RGB image of {w}x{h} needs {w * h * 3} bytes, got {len(image.raw_rgb)}", field="image"
            )
        return np.frombuffer(image.raw_rgb, dtype=np.uint8).reshape(h, w, 3)
    data = image.encoded
    if image.base64 is not None:
        try:
            data = base64.b64decode(image.base64, validate=True)
        except (binascii.Error, ValueError):
            raise ImageDecodeError("is not valid base64", field="image") from None
    if not data:
        raise ImageDecodeError("no image bytes", field="image")
    if len(data) > max_bytes:
        raise ImageTooLarge(f"{len(data)} bytes exceeds the limit of {max_bytes}", field="image")
    fmt, w, h = header_size(data)
    check_size(w, h, max_pixels, f"{fmt.upper()} header: ")
    try:
        bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    except cv2.error:
        bgr = None
    if bgr is None or bgr.size == 0 or bgr.ndim != 3:
        raise ImageDecodeError(f"{fmt.upper()} image could not be decoded", field="image")
    check_size(bgr.shape[1], bgr.shape[0], max_pixels, "decoded ")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
