"""The pinhole camera of a dataset: intrinsics and image size in one validated type (Kubric's PerspectiveCamera).

`Camera` is what the generator's `camera` config section holds, what BOP's camera files describe and what `yolopose
predict --camera` builds for plain images. Pixel conventions are OpenCV's (docs/shard-format.md; integer
coordinates are pixel centres); K has no skew. Per-frame intrinsics inside shards and batches stay plain (3, 3)
arrays (`Frame.K`).

This is the one sanity check of intrinsics: every K read from a file (BOP's camera files, YCB-Video's `-meta.mat`, a
shard that `datagen verify` checks) becomes a Camera of its image, so a K with non-finite values, skew, a focal
length that is not positive or a principal point outside the image (K in other units, or of another image size) is
refused by the same rules, with one line naming where it came from.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from pydantic import Field, ValidationError, model_validator

from datagen.format.config import StrictConfig
from datagen.format.geometry import project_points

# The keys of BOP's dataset-level camera.json besides depth_scale (scene_camera.json holds cam_K per image instead).
BOP_CAMERA_KEYS: tuple[str, ...] = ("cx", "cy", "fx", "fy", "width", "height")


class CameraError(ValueError):
    """Intrinsics that cannot describe a pinhole camera; the message names where they came from."""


class Camera(StrictConfig):
    """Pinhole intrinsics (pixels) and image size; the defaults are YCB-V's UW camera at 640 x 480."""

    width: int = Field(640, gt=0, le=8192)
    height: int = Field(480, gt=0, le=8192)
    fx: float = Field(1066.778, gt=0)
    fy: float = Field(1067.487, gt=0)
    cx: float = 312.9869
    cy: float = 241.3109

    @model_validator(mode="after")
    def _principal_point_inside(self) -> Camera:
        # Real cameras have theirs near the image centre: one outside is a K of another image size or in other units.
        if not (0.0 < self.cx < self.width and 0.0 < self.cy < self.height):
            raise ValueError(
                f"the principal point ({self.cx}, {self.cy}) lies outside the {self.width}x{self.height} image"
            )
        return self

    @property
    def K(self) -> np.ndarray:  # noqa: N802 (the standard name)
        """The (3, 3) float64 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64)

    @classmethod
    def from_K(cls, K: np.ndarray | Sequence[float], width: int, height: int, where: str = "K") -> Camera:  # noqa: N802, N803
        """The camera of a (3, 3) intrinsic matrix (or its 9 values, row-major) and an image size."""
        try:
            matrix = np.asarray(K, np.float64)
        except (TypeError, ValueError):  # ragged lists, strings: as unusable as a wrong count
            matrix = np.zeros(0)
        if matrix.size != 9 or not np.all(np.isfinite(matrix)):
            raise CameraError(f"{where}: intrinsics need 9 finite values, got {np.asarray(K, object).tolist()}")
        matrix = matrix.reshape(3, 3)
        if matrix[0, 1] != 0.0 or np.any(matrix[1:, 0] != 0.0) or matrix[2, 1] != 0.0 or matrix[2, 2] != 1.0:
            raise CameraError(f"{where}: {matrix.tolist()} is not a pinhole K [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
        values = dict(fx=matrix[0, 0], fy=matrix[1, 1], cx=matrix[0, 2], cy=matrix[1, 2], width=width, height=height)
        return cls.validated(values, where)

    @classmethod
    def validated(cls, values: Mapping[str, object], where: str) -> Camera:
        """A Camera from field values; a bad value raises one CameraError line naming `where` and the field."""
        try:
            return cls.model_validate(dict(values))
        except ValidationError as err:
            first = err.errors(include_url=False)[0]
            if not first["loc"]:  # a rule over several fields (the principal point): its message names the values
                raise CameraError(f"{where}: {first['ctx']['error']}") from None
            field = ".".join(str(part) for part in first["loc"])
            raise CameraError(f"{where}: {field}: {first['msg']} (got {first.get('input')!r})") from None

    def scaled(self, width: int, height: int) -> Camera:
        """The same camera at another resolution, so the field of view is kept (`datagen generate --width --height`).

        fx, cx are scaled by the width ratio, fy, cy by the height ratio: the principal point scales about the image
        corner, as the generator always has. Resizing an existing image (yolopose.data.augment.ImageAffine.camera)
        keeps pixel centres instead and differs from this by 0.5 * (scale - 1) px.
        """
        sx, sy = width / self.width, height / self.height
        values = dict(width=width, height=height, fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy)
        return self.validated(values, f"camera scaled to {width}x{height}")

    def project(self, points: np.ndarray, R: np.ndarray | None, t: np.ndarray | None) -> np.ndarray:  # noqa: N803
        """Pixel coordinates (..., P, 2) of points (..., P, 3) posed by R, t (see datagen.format.geometry)."""
        return project_points(points, R, t, self.K)

    # -- BOP camera files ----------------------------------------------------------------------------------------------

    @classmethod
    def from_bop(cls, entry: Mapping[str, object], width: int, height: int, where: str = "scene_camera.json") -> Camera:
        """The camera of one image's scene_camera.json entry (`cam_K`, row-major; BOP gives no size there)."""
        if not isinstance(entry, Mapping) or "cam_K" not in entry:
            raise CameraError(f"{where}: a camera entry needs cam_K")
        return cls.from_K(entry["cam_K"], width, height, f"{where} cam_K")

    def to_bop(self) -> dict[str, list[float]]:
        """The scene_camera.json entry of an image: {'cam_K': 9 values, row-major} (callers add depth_scale)."""
        return {"cam_K": self.K.reshape(-1).tolist()}

    @classmethod
    def from_bop_camera_json(cls, content: Mapping[str, object], where: str = "camera.json") -> Camera:
        """The camera of a dataset-level camera.json: {'cx', 'cy', 'fx', 'fy', 'width', 'height', ...}."""
        if not isinstance(content, Mapping) or any(k not in content for k in BOP_CAMERA_KEYS):
            raise CameraError(f"{where} needs the keys {list(BOP_CAMERA_KEYS)}")
        return cls.validated({k: content[k] for k in BOP_CAMERA_KEYS}, where)

    def to_bop_camera_json(self, depth_scale: float | None = None) -> dict[str, float | int]:
        """The dataset-level camera.json content (keys sorted as BOP writes them; depth_scale if given)."""
        content: dict[str, float | int] = {"cx": float(self.cx), "cy": float(self.cy)}
        if depth_scale is not None:
            content["depth_scale"] = float(depth_scale)
        content.update(fx=float(self.fx), fy=float(self.fy), height=int(self.height), width=int(self.width))
        return content
