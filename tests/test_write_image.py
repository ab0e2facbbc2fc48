"""codecs.write_image: the suffix picks the encoding, the write is atomic, bad input names the file."""

import cv2
import numpy as np
import pytest

from datagen.format.codecs import CodecError, write_image


def _rgb() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)


def test_png_is_lossless_rgb_and_leaves_no_temp(tmp_path):
    image = _rgb()
    path = write_image(tmp_path / "overlay.png", image)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    np.testing.assert_array_equal(cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB), image)
    assert [p.name for p in tmp_path.iterdir()] == ["overlay.png"]


@pytest.mark.parametrize("suffix", [".jpg", ".jpeg", ".JPG"])
def test_jpeg_suffixes_write_jpeg(tmp_path, suffix):
    image = np.full((16, 16, 3), (200, 40, 10), np.uint8)  # red in RGB
    path = write_image(tmp_path / f"sheet{suffix}", image, quality=95)
    assert path.read_bytes()[:2] == b"\xff\xd8"
    np.testing.assert_allclose(cv2.imread(str(path))[8, 8], (10, 40, 200), atol=4)  # BGR on disk


def test_single_channel_png_stays_single_channel(tmp_path):
    mask = np.zeros((10, 12), np.uint8)
    mask[2:5, 3:7] = 255
    path = write_image(tmp_path / "000000_000000.png", mask)
    np.testing.assert_array_equal(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), mask)


@pytest.mark.parametrize(
    ("name", "image", "match"),
    [
        ("sheet.bmp", np.zeros((4, 4, 3), np.uint8), r"sheet\.bmp: an image file name must end in one of"),
        ("mask.jpg", np.zeros((4, 4), np.uint8), r"mask\.jpg: a single-channel image must be uint8 and \.png"),
        ("depth.png", np.zeros((4, 4), np.uint16), r"depth\.png: a single-channel image must be uint8"),
        ("float.png", np.zeros((4, 4, 3), np.float32), r"an image must be \(H, W, 3\) uint8 RGB"),
    ],
)
def test_bad_input_raises_and_writes_nothing(tmp_path, name, image, match):
    with pytest.raises(CodecError, match=match):
        write_image(tmp_path / name, image)
    assert list(tmp_path.iterdir()) == []
