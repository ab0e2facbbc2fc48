"""Training augmentation: photometric changes (labels untouched) and image-space affines (labels and K follow), and
the resize to the model input that training, evaluation and prediction share (`to_model_input`).

Geometric augmentation is limited to per-axis scale plus translation. Such an affine on the image is exactly a new
camera matrix (fx*s, cx*s + shift), so R and t stay valid and every label can be transformed in closed form. As the
model never sees K, a zoom's t_z and K labels are those of a camera s times nearer (`nearer_camera`). There is
no in-plane rotation: the rotated visible box could only be recomputed exactly from the visible mask, which the loader
does not decode. There is no flip: a mirror image is not a pose of the same (chiral) object.

Pixel conventions (OpenCV / BOP): integer pixel coordinates are pixel centres, so an image of width W spans
[-0.5, W - 0.5] in point coordinates (keypoints, K), while boxes are mapped as values of the edge frame [0, W]
(a box x, y, w, h is BOP's: x and x + w are the centres of its first and last pixel columns). An affine is stored
in the edge frame as e' = s * e + shift; in point coordinates it is u' = s * (u + 0.5) + shift - 0.5. cv2.resize
and cv2.warpAffine use the same convention.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import cv2
import numpy as np
from pydantic import Field, model_validator

from datagen.format.codecs import LUMA_WEIGHTS
from datagen.format.config import StrictConfig

Probability = Annotated[float, Field(ge=0.0, le=1.0)]


def _check_range(name: str, low_high: tuple[float, float]) -> None:
    if low_high[0] > low_high[1]:
        raise ValueError(f"{name}: the lower bound {low_high[0]} exceeds the upper bound {low_high[1]}")


class PhotometricConfig(StrictConfig):
    """Colour jitter, blur, noise and JPEG re-compression; each applied with its own probability."""

    p_color: Probability = 0.8
    brightness: float = Field(0.3, ge=0.0, lt=1.0)  # multiplicative factor drawn from [1 - b, 1 + b]
    contrast: float = Field(0.3, ge=0.0, lt=1.0)
    saturation: float = Field(0.3, ge=0.0, lt=1.0)
    hue: float = Field(0.03, ge=0.0, le=0.5)  # shift as a fraction of the full hue circle
    p_blur: Probability = 0.2
    blur_sigma: tuple[float, float] = (0.3, 1.5)  # pixels
    p_noise: Probability = 0.2
    noise_std: tuple[float, float] = (2.0, 8.0)  # grey levels of the uint8 image
    p_jpeg: Probability = 0.3
    jpeg_quality: tuple[int, int] = (40, 95)

    @model_validator(mode="after")
    def _ranges(self) -> PhotometricConfig:
        _check_range("blur_sigma", self.blur_sigma)
        _check_range("noise_std", self.noise_std)
        _check_range("jpeg_quality", self.jpeg_quality)
        quality_ok = 1 <= self.jpeg_quality[0] <= self.jpeg_quality[1] <= 100
        if self.blur_sigma[0] <= 0 or self.noise_std[0] < 0 or not quality_ok:
            raise ValueError("blur_sigma must be > 0, noise_std >= 0 and jpeg_quality within 1..100")
        return self


class GeometricConfig(StrictConfig):
    """Random zoom about the image centre plus translation, applied with probability p."""

    p: Probability = 0.5
    scale: tuple[float, float] = (0.8, 1.25)  # zoom factor, drawn log-uniformly
    translate: float = Field(0.1, ge=0.0, le=1.0)  # maximum shift as a fraction of the output width / height

    @model_validator(mode="after")
    def _ranges(self) -> GeometricConfig:
        _check_range("scale", self.scale)
        if self.scale[0] <= 0:
            raise ValueError(f"scale must be positive, got {self.scale}")
        return self


class AugmentConfig(StrictConfig):
    """Training augmentation; evaluation loaders never augment, whatever this says."""

    enabled: bool = True
    photometric: PhotometricConfig = PhotometricConfig()
    geometric: GeometricConfig = GeometricConfig()


@dataclass(frozen=True)
class ImageAffine:
    """Per-axis scale and shift in the edge frame: e' = scale * e + shift (see the module docstring)."""

    sx: float = 1.0
    sy: float = 1.0
    tx: float = 0.0
    ty: float = 0.0

    def then(self, other: ImageAffine) -> ImageAffine:
        """This affine followed by `other`."""
        return ImageAffine(
            other.sx * self.sx, other.sy * self.sy, other.sx * self.tx + other.tx, other.sy * self.ty + other.ty
        )

    def matrix(self) -> np.ndarray:
        """The (3, 3) map of point (pixel-centre) coordinates: u' = M @ (u, v, 1)."""
        return np.array(
            [[self.sx, 0.0, self.tx + 0.5 * self.sx - 0.5], [0.0, self.sy, self.ty + 0.5 * self.sy - 0.5], [0, 0, 1.0]]
        )

    def points(self, uv: np.ndarray) -> np.ndarray:
        """Transform point coordinates (..., 2) in pixels."""
        m = self.matrix()
        return uv * np.array([m[0, 0], m[1, 1]]) + np.array([m[0, 2], m[1, 2]])

    def boxes(self, xywh: np.ndarray) -> np.ndarray:
        """Transform boxes (n, 4) x, y, w, h in the edge frame."""
        scale = np.array([self.sx, self.sy, self.sx, self.sy])
        return xywh * scale + np.array([self.tx, self.ty, 0.0, 0.0])

    def camera(self, K: np.ndarray) -> np.ndarray:
        """The intrinsics of the transformed image: projecting with them gives the transformed points."""
        return self.matrix() @ K


def resize_affine(src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> ImageAffine:
    """The affine of resizing an image of size src_hw (h, w) to dst_hw, as cv2.resize does it."""
    return ImageAffine(dst_hw[1] / src_hw[1], dst_hw[0] / src_hw[0])


def to_model_input(
    image: np.ndarray, K: np.ndarray, input_hw: tuple[int, int], augment: ImageAffine | None = None
) -> tuple[np.ndarray, np.ndarray, ImageAffine]:
    """An RGB image (H, W, 3) and its intrinsics K at the model input size: the one preprocessing of training,
    evaluation and prediction.

    The resize, followed by `augment` (an affine of the input-size image, e.g. from sample_geometric) when given, is
    one affine and one resampling. Returns the image (input_hw, 3), its K (float64) and the affine (for the labels).
    """
    affine = resize_affine(image.shape[:2], input_hw)
    if augment is not None:
        affine = affine.then(augment)
    return warp_image(image, affine, input_hw), affine.camera(np.asarray(K, np.float64)), affine


def sample_geometric(rng: np.random.Generator, config: GeometricConfig, out_hw: tuple[int, int]) -> ImageAffine:
    """A random zoom about the centre of an out_hw image plus a shift, or the identity with probability 1 - p."""
    if rng.random() >= config.p:
        return ImageAffine()
    scale = float(np.exp(rng.uniform(np.log(config.scale[0]), np.log(config.scale[1]))))
    shift = rng.uniform(-config.translate, config.translate, size=2) * np.array([out_hw[1], out_hw[0]])
    centre = np.array([out_hw[1], out_hw[0]]) / 2.0
    tx, ty = (1.0 - scale) * centre + shift
    return ImageAffine(scale, scale, float(tx), float(ty))


def nearer_camera(K: np.ndarray, t: np.ndarray, zoom: float) -> tuple[np.ndarray, np.ndarray]:
    """The camera and translation labels (K', t' (n, 3)) of an image zoomed by `zoom` about a point, read as the
    unzoomed camera `zoom` times nearer: t_z / zoom, K' with the focal lengths divided by `zoom` again (the principal
    point stays where the zoom moved it), t_x, t_y unchanged, so the centroid projects where it is in the image.

    The model regresses t_z from appearance and never sees K: under the zoomed camera's K (t_z unchanged) a zoomed
    object would be an object that looks `zoom` times nearer but is labelled at its old depth. Exact for the centroid;
    for the other points the weak-perspective reading (an object's depth extent small against t_z).
    """
    K = np.array(K, np.float64)
    K[0, :2] /= zoom
    K[1, 1] /= zoom
    t = np.array(t, np.float64)
    t[:, 2] /= zoom
    return K, t


def warp_image(image: np.ndarray, affine: ImageAffine, out_hw: tuple[int, int]) -> np.ndarray:
    """Resample `image` under `affine` into an out_hw image; uncovered pixels are black."""
    size = (out_hw[1], out_hw[0])
    if affine == resize_affine(image.shape[:2], out_hw):
        if size == (image.shape[1], image.shape[0]):
            return image
        # A pure resize: area averaging avoids aliasing when shrinking, and is what the affine describes exactly.
        shrink = affine.sx < 1.0 or affine.sy < 1.0
        return cv2.resize(image, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return cv2.warpAffine(
        image, affine.matrix()[:2], size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )


def clip_boxes(xywh: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Clip boxes (n, 4) to an image of size hw; returns the clipped boxes and the fraction of each box area kept."""
    x0 = np.clip(xywh[:, 0], 0.0, hw[1])
    y0 = np.clip(xywh[:, 1], 0.0, hw[0])
    x1 = np.clip(xywh[:, 0] + xywh[:, 2], 0.0, hw[1])
    y1 = np.clip(xywh[:, 1] + xywh[:, 3], 0.0, hw[0])
    clipped = np.stack([x0, y0, x1 - x0, y1 - y0], axis=1)
    area = xywh[:, 2] * xywh[:, 3]
    kept = np.divide(clipped[:, 2] * clipped[:, 3], area, out=np.zeros(len(xywh)), where=area > 0)
    return clipped, kept


def color_jitter(image: np.ndarray, rng: np.random.Generator, config: PhotometricConfig) -> np.ndarray:
    """Brightness, contrast (about the mean grey) and saturation (towards grey), then a hue shift in HSV.

    The first three compose into one affine colour map x -> c*b*S @ x + (1 - c)*m (S blends towards the luma grey,
    m is the mean grey after brightness), applied by cv2.transform in one saturating uint8 pass.
    """
    b, c, s = (rng.uniform(1.0 - r, 1.0 + r) for r in (config.brightness, config.contrast, config.saturation))
    hue_shift = rng.uniform(-config.hue, config.hue)
    mean_grey = b * float(np.dot(LUMA_WEIGHTS, cv2.mean(image)[:3]))
    blend = s * np.eye(3) + (1.0 - s) * np.outer(np.ones(3), LUMA_WEIGHTS)
    matrix = np.concatenate([c * b * blend, np.full((3, 1), (1.0 - c) * mean_grey)], axis=1)
    out = cv2.transform(image, matrix.astype(np.float32))
    # OpenCV stores 8-bit hue in 0..179 (degrees / 2); a shift that rounds to 0 skips the lossy HSV round trip.
    hue_steps = int(round(hue_shift * 180))
    if hue_steps != 0:
        out = cv2.cvtColor(cv2.LUT(cv2.cvtColor(out, cv2.COLOR_RGB2HSV), _hue_lut(hue_steps)), cv2.COLOR_HSV2RGB)
    return out


def _hue_lut(steps: int) -> np.ndarray:
    """A (1, 256, 3) cv2.LUT table rotating the hue channel of an 8-bit HSV image by `steps`, S and V unchanged."""
    identity = np.arange(256)
    return np.stack([(identity + steps) % 180, identity, identity], axis=-1).astype(np.uint8)[None]


def gaussian_blur(image: np.ndarray, rng: np.random.Generator, config: PhotometricConfig) -> np.ndarray:
    sigma = rng.uniform(*config.blur_sigma)
    return cv2.GaussianBlur(image, (0, 0), sigmaX=sigma, sigmaY=sigma)


def gaussian_noise(image: np.ndarray, rng: np.random.Generator, config: PhotometricConfig) -> np.ndarray:
    """Additive Gaussian noise, rounded to whole grey levels."""
    std = rng.uniform(*config.noise_std)
    # OpenCV's generator is ~3x faster than numpy's normal here; seeding it from rng keeps the sample reproducible
    # (its state is per thread, and each loader worker draws its samples one after another).
    cv2.setRNGSeed(int(rng.integers(2**31)))
    # float32 noise, rounded by the saturating add: faster than drawing int16 and adding that (same distribution).
    noise = np.empty(image.shape, np.float32)
    channels = image.shape[2]
    cv2.randn(noise, (0.0,) * channels, (std,) * channels)  # per channel: scalars would noise channel 0 only
    return cv2.add(image, noise, dtype=cv2.CV_8U)


def jpeg_recompress(image: np.ndarray, rng: np.random.Generator, config: PhotometricConfig) -> np.ndarray:
    quality = int(rng.integers(config.jpeg_quality[0], config.jpeg_quality[1] + 1))
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("OpenCV failed to JPEG-encode an augmented image")
    return cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def photometric(image: np.ndarray, rng: np.random.Generator, config: PhotometricConfig) -> np.ndarray:
    """Apply each photometric step with its probability, in a fixed order (JPEG last, as a camera would)."""
    steps = (
        (config.p_color, color_jitter),
        (config.p_blur, gaussian_blur),
        (config.p_noise, gaussian_noise),
        (config.p_jpeg, jpeg_recompress),
    )
    for probability, step in steps:
        if rng.random() < probability:
            image = step(image, rng, config)
    return image
