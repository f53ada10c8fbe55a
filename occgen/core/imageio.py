"""Image decoding and encoding with OpenCV, with checks that turn bad bytes into clear reasons.

All arrays handed around the library are RGB (or RGBA) ``uint8``; the BGR order of OpenCV stays
inside this module.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np

from .errors import OccgenError

MAX_PIXELS = 100_000_000  # refuse photos above this before decoding them


class BadImage(OccgenError, ValueError):
    """Bytes that are not a usable photo; the message is the one-line reason."""


def sniff_format(data: bytes) -> str | None:
    """The container format from the magic bytes: jpeg, png, webp, gif, bmp, tiff or None."""
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    if data[:6] in (b"GIF87a", b"GIF89a"):
        return "gif"
    if data[:2] == b"BM":
        return "bmp"
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        return "tiff"
    return None


def probe_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) read from the header without decoding (see :func:`probe`), or None."""
    found = probe(data)
    return None if found is None else found[:2]


def probe(data: bytes) -> tuple[int, int, str] | None:
    """(width, height, kind) from a JPEG, PNG, WebP, GIF or BMP header without decoding, or None
    if not found.

    ``kind`` names what decoding converts to 8-bit RGB: ``grayscale``, ``CMYK`` (JPEG with four
    components), ``16-bit`` (PNG), or ``""`` for plain 8-bit colour.
    """
    fmt = sniff_format(data)
    if fmt == "png" and len(data) >= 26:
        w, h = struct.unpack(">II", data[16:24])
        depth, colour = data[24], data[25]
        return w, h, "16-bit" if depth == 16 else ("grayscale" if colour in (0, 4) else "")
    if fmt == "gif" and len(data) >= 10:
        w, h = struct.unpack("<HH", data[6:10])
        return w, h, ""
    if fmt == "bmp" and len(data) >= 26:
        w, h = struct.unpack("<ii", data[18:26])
        return abs(w), abs(h), ""
    if fmt == "webp" and len(data) >= 30:
        chunk = data[12:16]
        if chunk == b"VP8X":
            w = 1 + int.from_bytes(data[24:27], "little")
            h = 1 + int.from_bytes(data[27:30], "little")
            return w, h, ""
        if chunk == b"VP8 ":
            w, h = struct.unpack("<HH", data[26:30])
            return w & 0x3FFF, h & 0x3FFF, ""
        if chunk == b"VP8L" and len(data) >= 25:
            bits = int.from_bytes(data[21:25], "little")
            return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1, ""
        return None
    if fmt == "jpeg":
        i = 2
        n = len(data)
        while i + 4 <= n:
            if data[i] != 0xFF:
                i += 1
                continue
            marker = data[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
                i += 1 if marker == 0xFF else 2
                continue
            seg_len = struct.unpack(">H", data[i + 2:i + 4])[0]
            if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                if i + 10 > n:
                    return None
                h, w = struct.unpack(">HH", data[i + 5:i + 9])
                return w, h, {1: "grayscale", 4: "CMYK"}.get(data[i + 9], "")
            i += 2 + seg_len
    return None


def check_name(name: str, data: bytes) -> None:
    """Refuse bytes whose format contradicts their file name (PNG or WebP bytes under .jpg)."""
    fmt = sniff_format(data)
    ext = name.rsplit(".", 1)[-1].lower() if "." in name else ""
    expected = {"jpg": "jpeg", "jpeg": "jpeg", "png": "png", "webp": "webp"}.get(ext)
    if expected and fmt and fmt != expected:
        raise BadImage(f"{fmt.upper()} bytes under a .{ext} name")


#: the colour that transparent parts of a photo with an alpha channel are flattened onto (black,
#: as the padding of aligned face crops is), so a face is never read as whatever colour happens to
#: sit under its transparent pixels
ALPHA_BACKGROUND = (0, 0, 0)


def decode_rgb(data: bytes, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Decode a photo to RGB uint8: grayscale and 16-bit inputs are converted, and a photo with an
    alpha channel is flattened onto :data:`ALPHA_BACKGROUND`.

    Raises :class:`BadImage` with a one-line reason for empty, unknown, oversized or broken bytes.
    The size is read from the header first (JPEG, PNG, WebP, GIF, BMP) and refused above
    ``max_pixels`` before anything is decoded; OpenCV itself refuses any other format above the
    same limit (``OPENCV_IO_MAX_IMAGE_PIXELS``, which importing occgen sets).
    """
    if not data:
        raise BadImage("empty file")
    fmt = sniff_format(data)
    if fmt is None:
        raise BadImage("not an image (unknown file signature)")
    size = probe_size(data)
    if size is not None:
        w, h = size
        if w == 0 or h == 0:
            raise BadImage(f"{fmt} header gives an empty size {w}x{h}")
        if w * h > max_pixels:
            raise BadImage(f"{fmt} of {w}x{h} is larger than the {max_pixels} pixel limit; refused before decoding")
    if fmt == "jpeg" and b"\xff\xd9" not in data[-4096:]:
        raise BadImage("truncated JPEG (no end-of-image marker)")
    arr = np.frombuffer(data, dtype=np.uint8)
    try:
        img = cv2.imdecode(arr, cv2.IMREAD_COLOR if fmt == "jpeg" else cv2.IMREAD_UNCHANGED)
    except cv2.error as e:  # OpenCV's own size limit, or a decoder that gave up
        raise BadImage(f"{fmt} bytes could not be decoded ({str(e).strip().splitlines()[-1][:120]})") from None
    if img is None:
        raise BadImage(f"{fmt} bytes could not be decoded")
    if img.dtype != np.uint8:
        img = (img / 257).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        rgb = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB).astype(np.float32)
        alpha = img[:, :, 3:4].astype(np.float32) / 255.0
        background = np.asarray(ALPHA_BACKGROUND, np.float32)
        return np.clip(rgb * alpha + background * (1.0 - alpha) + 0.5, 0, 255).astype(np.uint8)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_any(data: bytes) -> np.ndarray:
    """Decode keeping the alpha channel: RGB (H, W, 3) or RGBA (H, W, 4) uint8, or gray (H, W)."""
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise BadImage("bytes could not be decoded")
    if img.dtype != np.uint8:
        img = (img / 257).astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    return img


def png_params(level: int) -> list[int]:
    """OpenCV's PNG parameters for occgen's compression levels (see :func:`encode_png`)."""
    if level == 0:
        return [cv2.IMWRITE_PNG_COMPRESSION, 0, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
    if level == 1:
        return [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
                cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]
    return [cv2.IMWRITE_PNG_COMPRESSION, int(level)]


def _png_bytes(bgr_or_gray: np.ndarray, level: int) -> bytes:
    ok, buf = cv2.imencode(".png", bgr_or_gray, png_params(level))
    if not ok:  # pragma: no cover - OpenCV fails only on invalid arrays
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def encode_png(img: np.ndarray, level: int = 1) -> bytes:
    """PNG bytes of an RGB, RGBA or gray uint8 array.

    Level 1 uses zlib's run-length strategy with the Sub filter: faster than OpenCV's default at
    the same size for cut-out objects.  Level 0 stores the pixels uncompressed (and
    leaves compression to the Parquet shard's zstd); 2-9 are zlib's usual levels.
    """
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
    elif img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    return _png_bytes(img, level)


def encode_cutout_png(rgb: np.ndarray, mask: np.ndarray, level: int = 1) -> bytes:
    """RGBA PNG bytes of the pixels of ``rgb`` under a 0/1 ``mask``, with the mask as alpha.

    Outside the mask the pixel is (0, 0, 0, 0); under it, the colour with alpha 255.  The same
    bytes as ``encode_png`` of that RGBA array, built in two OpenCV passes instead of NumPy ones.
    """
    bgra = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGRA)
    return _png_bytes(cv2.bitwise_and(bgra, bgra, mask=mask), level)


def encode_jpeg(img: np.ndarray, quality: int = 95) -> bytes:
    """JPEG bytes of an RGB uint8 array."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def image_cell(data: bytes, path: str | None = None) -> dict:
    """A Hugging Face ``Image`` struct value."""
    return {"bytes": data, "path": path}
