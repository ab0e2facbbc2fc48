"""Image codecs for shards: RGB as JPEG / PNG, depth and label masks as 16-bit PNG, all through OpenCV (fast, and
deterministic: the same array always gives the same bytes).

OpenCV works in BGR; every function here takes and returns RGB so that the swap happens in exactly one place.
`write_image` is the one way the project writes an image file (overlays, contact sheets, BOP masks).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from datagen.format.atomic import write_bytes_atomic

IMAGE_ENCODINGS: tuple[str, ...] = ("jpeg", "png")
# JPEG chroma subsampling: "420" halves the colour resolution (OpenCV's default), "444" keeps it.
JPEG_SUBSAMPLINGS = {"420": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, "444": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444}
JPEG_MAGIC = b"\xff\xd8"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# Every complete PNG ends with this IEND chunk (length 0, type, CRC).
PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"
# An image file's suffix decides its encoding.
IMAGE_SUFFIXES = {".png": "png", ".jpg": "jpeg", ".jpeg": "jpeg"}
# BOP ycbv depth_scale: one stored unit is 0.1 mm, so uint16 covers depths up to 6.5535 m.
DEPTH_UNITS_PER_METRE = 10_000.0
MAX_DEPTH_M = np.iinfo(np.uint16).max / DEPTH_UNITS_PER_METRE


class CodecError(ValueError):
    """An array that cannot be encoded, or bytes that cannot be decoded; the message says which and why."""


def encode_image(rgb: np.ndarray, encoding: str = "jpeg", quality: int = 90, subsampling: str = "420") -> bytes:
    """Encode an (H, W, 3) uint8 RGB image as 'jpeg' (quality 1..100, chroma subsampling '420' or '444') or
    lossless 'png'."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise CodecError(f"an image must be (H, W, 3) uint8 RGB, got shape {rgb.shape} dtype {rgb.dtype}")
    if encoding == "jpeg":
        if not 1 <= int(quality) <= 100:
            raise CodecError(f"JPEG quality must be in 1..100, got {quality}")
        if subsampling not in JPEG_SUBSAMPLINGS:
            raise CodecError(f"JPEG subsampling must be one of {list(JPEG_SUBSAMPLINGS)}, got {subsampling!r}")
        params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
        params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, JPEG_SUBSAMPLINGS[subsampling]]
        return _imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
    if encoding == "png":
        return _imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    raise CodecError(f"unknown image encoding {encoding!r}; choose one of {list(IMAGE_ENCODINGS)}")


def image_encoding_of(data: bytes | np.ndarray) -> str | None:
    """'jpeg' or 'png' from the leading bytes of an encoded image; None for anything else."""
    head = _as_buffer(data)[:8].tobytes()
    if head.startswith(JPEG_MAGIC):
        return "jpeg"
    if head == PNG_MAGIC:
        return "png"
    return None


def decode_image(data: bytes | np.ndarray) -> np.ndarray:
    """Decode JPEG / PNG bytes into an (H, W, 3) uint8 RGB image."""
    buffer = _complete(_as_buffer(data))
    bgr = cv2.imdecode(buffer, cv2.IMREAD_COLOR)
    if bgr is None:
        raise CodecError(f"{len(buffer)} bytes are not a decodable JPEG / PNG image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def decode_single_channel(data: bytes | np.ndarray) -> np.ndarray:
    """Decode a single-channel PNG (8 or 16 bit, e.g. BOP's depth and masks) into an (H, W) array as stored."""
    buffer = _complete(_as_buffer(data))
    array = cv2.imdecode(buffer, cv2.IMREAD_UNCHANGED)
    if array is None or array.ndim != 2:
        raise CodecError(f"{len(buffer)} bytes are not a single-channel PNG")
    return array


def encode_png16(array: np.ndarray) -> bytes:
    """Encode an (H, W) uint16 array (depth units or instance labels) as a lossless 16-bit PNG."""
    array = np.asarray(array)
    if array.dtype != np.uint16 or array.ndim != 2:
        raise CodecError(f"a 16-bit PNG needs an (H, W) uint16 array, got shape {array.shape} dtype {array.dtype}")
    return _imencode(".png", array, [cv2.IMWRITE_PNG_COMPRESSION, 3])


def decode_png16(data: bytes | np.ndarray) -> np.ndarray:
    """Decode a 16-bit single-channel PNG into an (H, W) uint16 array."""
    array = cv2.imdecode(_complete(_as_buffer(data)), cv2.IMREAD_UNCHANGED)
    if array is None or array.dtype != np.uint16 or array.ndim != 2:
        raise CodecError(f"{len(_as_buffer(data))} bytes are not a single-channel 16-bit PNG")
    return array


def encode_depth(depth_m: np.ndarray) -> bytes:
    """Encode an (H, W) depth map in metres (0 = no depth) as a 16-bit PNG in units of 0.1 mm."""
    depth_m = np.asarray(depth_m, np.float64)
    if depth_m.ndim != 2:
        raise CodecError(f"a depth map must be (H, W), got shape {depth_m.shape}")
    # A silent clip would turn far surfaces into wrong, plausible depths, so out-of-range values are an error.
    if not np.all(np.isfinite(depth_m)) or depth_m.min(initial=0.0) < 0.0 or depth_m.max(initial=0.0) > MAX_DEPTH_M:
        raise CodecError(
            f"depth must be finite and in [0, {MAX_DEPTH_M} m] (uint16 in 0.1 mm), "
            f"got range [{np.nanmin(depth_m)}, {np.nanmax(depth_m)}]"
        )
    return encode_png16(np.rint(depth_m * DEPTH_UNITS_PER_METRE).astype(np.uint16))


def decode_depth(data: bytes | np.ndarray) -> np.ndarray:
    """Decode a 16-bit depth PNG (0.1 mm units) into an (H, W) float32 depth map in metres."""
    return (decode_png16(data).astype(np.float64) / DEPTH_UNITS_PER_METRE).astype(np.float32)


def write_image(path: str | Path, image: np.ndarray, *, quality: int = 90) -> Path:
    """Write an (H, W, 3) uint8 RGB image, or an (H, W) uint8 single-channel PNG, atomically (temp file + rename).

    The suffix decides the encoding: .png (lossless) or .jpg / .jpeg (RGB only, at `quality`). Returns the path.
    """
    path = Path(path)
    encoding = IMAGE_SUFFIXES.get(path.suffix.lower())
    if encoding is None:
        raise CodecError(f"{path}: an image file name must end in one of {list(IMAGE_SUFFIXES)}")
    image = np.asarray(image)
    if image.ndim != 2:
        data = encode_image(image, encoding, quality)
    elif image.dtype == np.uint8 and encoding == "png":
        data = _imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    else:
        raise CodecError(f"{path}: a single-channel image must be uint8 and .png, got {image.dtype}")
    write_bytes_atomic(path, data)
    return path


# ITU-R BT.601 luma weights of RGB (what OpenCV's RGB2GRAY uses): brightness statistics and colour augmentation.
LUMA_WEIGHTS = np.array([0.299, 0.587, 0.114], np.float32)


def mean_luma(image: np.ndarray) -> float:
    """Mean BT.601 luma (0-255) of an (H, W, 3) RGB image: its overall brightness."""
    return float((np.asarray(image, np.float32) @ LUMA_WEIGHTS).mean())


def clipped_fraction(image: np.ndarray) -> float:
    """Fraction of the pixels of an (H, W, 3) uint8 image with at least one channel at 255 (blown-out highlights).

    The one measure of over-exposure for synthetic and real frames alike (YCB-V test frame 48/1: 0.244).
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.dtype != np.uint8:
        raise CodecError(f"clipped_fraction needs an (H, W, C) uint8 image, got {image.dtype} {image.shape}")
    return float((image == 255).any(axis=-1).mean())


def _imencode(extension: str, array: np.ndarray, params: list[int]) -> bytes:
    ok, buffer = cv2.imencode(extension, np.ascontiguousarray(array), params)
    if not ok:
        raise CodecError(f"OpenCV could not encode a {array.shape} {array.dtype} array as {extension}")
    return buffer.tobytes()


def _complete(buffer: np.ndarray) -> np.ndarray:
    """The buffer, after checking that a PNG is not cut short: libpng would print a stray `libpng error` line to
    stderr (outside Python, so it cannot be captured) before OpenCV returns None."""
    if buffer[:8].tobytes() == PNG_MAGIC and buffer[-len(PNG_END) :].tobytes() != PNG_END:
        raise CodecError(f"{len(buffer)} bytes are a truncated PNG (no IEND chunk at the end)")
    return buffer


def _as_buffer(data: bytes | np.ndarray) -> np.ndarray:
    return (
        np.frombuffer(data, np.uint8)
        if isinstance(data, bytes | bytearray | memoryview)
        else np.asarray(data, np.uint8)
    )
