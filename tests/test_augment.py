"""Augmentation: affine label transforms agree with the image resampling and with a new K; photometric is seeded."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from yolopose.data.augment import (
    AugmentConfig,
    GeometricConfig,
    ImageAffine,
    PhotometricConfig,
    clip_boxes,
    photometric,
    resize_affine,
    sample_geometric,
    warp_image,
)

affines = st.builds(
    ImageAffine,
    st.floats(0.3, 3.0),
    st.floats(0.3, 3.0),
    st.floats(-200.0, 200.0),
    st.floats(-200.0, 200.0),
)


def _project(points, K):
    uvw = points @ K.T
    return uvw[:, :2] / uvw[:, 2:]


@settings(max_examples=50, deadline=None)
@given(affine=affines)
def test_new_camera_projects_to_transformed_points(affine):
    rng = np.random.default_rng(0)
    K = np.array([[600.0, 0.5, 318.2], [0.0, 610.0, 241.7], [0.0, 0.0, 1.0]])
    points = rng.uniform([-0.3, -0.2, 0.4], [0.3, 0.2, 1.5], size=(20, 3))
    expected = affine.points(_project(points, K))
    np.testing.assert_allclose(_project(points, affine.camera(K)), expected, atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(first=affines, second=affines)
def test_composition_applies_in_order(first, second):
    uv = np.array([[0.0, 0.0], [12.3, -4.5], [639.0, 479.0]])
    np.testing.assert_allclose(first.then(second).points(uv), second.points(first.points(uv)), atol=1e-9)
    boxes = np.array([[10.0, 20.0, 30.0, 40.0]])
    np.testing.assert_allclose(first.then(second).boxes(boxes), second.boxes(first.boxes(boxes)), atol=1e-9)


def test_box_edges_follow_the_points_of_their_pixel_centres():
    # A box x, y, w, h covers pixel centres x .. x + w - 1; its edges lie half a (scaled) pixel outside them, and
    # edge coordinates are point coordinates + 0.5.
    scale = np.array([1.7, 0.6])
    affine = ImageAffine(*scale, 13.0, -5.0)
    box = np.array([[10.0, 20.0, 5.0, 8.0]])
    first_centre, last_centre = affine.points(np.array([[10.0, 20.0], [14.0, 27.0]])) + 0.5
    out = affine.boxes(box)[0]
    np.testing.assert_allclose(out[:2], first_centre - 0.5 * scale, atol=1e-12)
    np.testing.assert_allclose(out[:2] + out[2:], last_centre + 0.5 * scale, atol=1e-12)


def _blob(hw, centre, sigma=3.0):
    v, u = np.mgrid[0 : hw[0], 0 : hw[1]].astype(np.float64)
    value = np.exp(-((u - centre[0]) ** 2 + (v - centre[1]) ** 2) / (2 * sigma**2))
    return np.repeat((value * 255).round().astype(np.uint8)[..., None], 3, axis=2)


def _intensity_centroid(image):
    weight = image[..., 0].astype(np.float64)
    v, u = np.mgrid[0 : image.shape[0], 0 : image.shape[1]]
    return np.array([(u * weight).sum(), (v * weight).sum()]) / weight.sum()


@pytest.mark.parametrize(
    ("src_hw", "dst_hw", "extra"),
    [
        ((120, 160), (240, 320), ImageAffine()),  # upscale: cv2.resize, linear
        ((240, 320), (96, 128), ImageAffine()),  # downscale: cv2.resize, area
        ((120, 160), (150, 160), ImageAffine()),  # one axis only
        ((120, 160), (120, 160), ImageAffine(1.3, 1.3, -20.5, 7.25)),  # warpAffine
        ((120, 160), (90, 200), ImageAffine(0.8, 0.8, 11.0, -3.5)),
    ],
)
def test_image_resampling_matches_the_point_transform(src_hw, dst_hw, extra):
    centre = np.array([70.3, 55.8])
    affine = resize_affine(src_hw, dst_hw).then(extra)
    warped = warp_image(_blob(src_hw, centre), affine, dst_hw)
    assert warped.shape == (*dst_hw, 3)
    np.testing.assert_allclose(_intensity_centroid(warped), affine.points(centre), atol=0.05)


def test_identity_resize_returns_the_image():
    image = _blob((20, 30), (10.0, 10.0))
    assert warp_image(image, resize_affine((20, 30), (20, 30)), (20, 30)) is image


def test_clip_boxes_reports_the_kept_area():
    boxes = np.array([[-10.0, 0.0, 20.0, 10.0], [5.0, 5.0, 10.0, 10.0], [200.0, 5.0, 10.0, 10.0], [3, 3, 0, 0]])
    clipped, kept = clip_boxes(boxes, (100, 100))
    np.testing.assert_allclose(clipped[0], [0.0, 0.0, 10.0, 10.0])
    np.testing.assert_allclose(clipped[1], boxes[1])
    np.testing.assert_allclose(kept, [0.5, 1.0, 0.0, 0.0])
    assert clipped[2, 2] == 0.0


def test_geometric_sampling_is_seeded_and_bounded():
    config = GeometricConfig(p=1.0, scale=(0.5, 2.0), translate=0.2)
    draws = [sample_geometric(np.random.default_rng(i), config, (480, 640)) for i in range(200)]
    assert draws[3] == sample_geometric(np.random.default_rng(3), config, (480, 640))
    scales = np.array([d.sx for d in draws])
    assert scales.min() >= 0.5 and scales.max() <= 2.0 and np.all([d.sx == d.sy for d in draws])
    # The image centre moves by at most the translation bound.
    shifts = np.array([d.points(np.array([319.5, 239.5])) - [319.5, 239.5] for d in draws])
    assert np.all(np.abs(shifts) <= np.array([0.2 * 640, 0.2 * 480]) + 1e-9)
    assert sample_geometric(np.random.default_rng(0), GeometricConfig(p=0.0), (480, 640)) == ImageAffine()


def test_photometric_is_seeded_and_keeps_the_format():
    image = np.random.default_rng(1).integers(0, 256, size=(48, 64, 3), dtype=np.uint8)
    config = PhotometricConfig(p_color=1.0, p_blur=1.0, p_noise=1.0, p_jpeg=1.0)
    first = photometric(image, np.random.default_rng(7), config)
    assert first.shape == image.shape and first.dtype == np.uint8
    assert np.array_equal(first, photometric(image, np.random.default_rng(7), config))
    assert not np.array_equal(first, photometric(image, np.random.default_rng(8), config))
    assert not np.array_equal(first, image)
    off = PhotometricConfig(p_color=0.0, p_blur=0.0, p_noise=0.0, p_jpeg=0.0)
    assert photometric(image, np.random.default_rng(7), off) is image


def test_color_jitter_without_range_is_the_identity():
    image = np.random.default_rng(2).integers(0, 256, size=(16, 16, 3), dtype=np.uint8)
    config = PhotometricConfig(
        p_color=1.0, brightness=0, contrast=0, saturation=0, hue=0, p_blur=0, p_noise=0, p_jpeg=0
    )
    assert np.array_equal(photometric(image, np.random.default_rng(0), config), image)


@pytest.mark.parametrize(
    "bad",
    [
        {"photometric": {"blur_sigma": (2.0, 1.0)}},
        {"photometric": {"jpeg_quality": (10, 101)}},
        {"photometric": {"p_noise": 1.5}},
        {"geometric": {"scale": (0.0, 1.0)}},
        {"geometric": {"scale": (1.2, 0.9)}},
        {"geometric": {"rotation": 10}},
    ],
)
def test_invalid_configs_are_rejected(bad):
    with pytest.raises(ValidationError):
        AugmentConfig.model_validate(bad)


def test_color_jitter_matches_the_float_reference():
    image = np.random.default_rng(4).integers(0, 256, size=(40, 50, 3), dtype=np.uint8)
    config = PhotometricConfig(p_color=1.0, hue=0.0, p_blur=0, p_noise=0, p_jpeg=0)
    out = photometric(image, np.random.default_rng(3), config)
    rng = np.random.default_rng(3)
    rng.random()  # the draw deciding whether colour jitter applies
    b, c, s = (rng.uniform(1 - r, 1 + r) for r in (config.brightness, config.contrast, config.saturation))
    luma = np.array([0.299, 0.587, 0.114])
    x = image * b
    x = (x - (x @ luma).mean()) * c + (x @ luma).mean()
    grey = (x @ luma)[..., None]
    expected = np.clip(np.round(grey + (x - grey) * s), 0, 255)
    assert np.abs(out.astype(np.float64) - expected).max() <= 1.0


def test_noise_has_the_drawn_spread():
    image = np.full((200, 200, 3), 128, np.uint8)
    config = PhotometricConfig(p_color=0, p_blur=0, p_noise=1.0, noise_std=(5.0, 5.0), p_jpeg=0)
    out = photometric(image, np.random.default_rng(0), config).astype(np.float64) - 128
    assert abs(out.mean()) < 0.1 and abs(out.std() - 5.0) < 0.1
