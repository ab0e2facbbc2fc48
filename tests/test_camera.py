"""datagen.format.camera.Camera: defaults, validation (the one check of K, also verify's), scaling, BOP camera files,
projection."""

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from pydantic import ValidationError
from test_shards import CONFIG, make_frames, make_object_set_meta, write_shard

from datagen.format.camera import Camera, CameraError
from datagen.format.geometry import project_points
from datagen.format.shards import init_dataset
from datagen.format.verify import verify_dataset


def test_camera_config_defaults_and_validation():
    K = Camera().K
    np.testing.assert_allclose(K, [[1066.778, 0, 312.9869], [0, 1067.487, 241.3109], [0, 0, 1]])
    with pytest.raises(ValidationError, match="greater than 0"):
        Camera(width=0)
    with pytest.raises(ValidationError, match="greater than 0"):
        Camera(fx=-1.0)


def test_scale_camera_keeps_the_field_of_view():
    camera = Camera()
    small = camera.scaled(camera.width // 4, camera.height // 4)
    assert small.fx / small.width == pytest.approx(camera.fx / camera.width)
    assert small.cy / small.height == pytest.approx(camera.cy / camera.height)


def test_scaled_is_the_former_scale_camera_formula():
    camera = Camera(width=640, height=480, fx=600.0, fy=610.0, cx=318.2, cy=241.7)
    small = camera.scaled(160, 96)
    assert (small.width, small.height) == (160, 96)
    np.testing.assert_allclose(
        [small.fx, small.fy, small.cx, small.cy], [600.0 / 4, 610.0 / 5, 318.2 / 4, 241.7 / 5], rtol=1e-15
    )
    assert camera.scaled(640, 480) == camera
    with pytest.raises(CameraError, match="width"):
        camera.scaled(0, 480)


def test_from_K_round_trip_and_rejects_non_pinhole_matrices():
    camera = Camera(width=320, height=240, fx=300.5, fy=301.25, cx=160.1, cy=119.9)
    assert Camera.from_K(camera.K, 320, 240) == camera
    assert Camera.from_K(camera.K.reshape(-1).tolist(), 320, 240) == camera
    skewed = camera.K.copy()
    skewed[0, 1] = 0.5
    with pytest.raises(CameraError, match="not a pinhole K"):
        Camera.from_K(skewed, 320, 240, "frame 3")
    with pytest.raises(CameraError, match="frame 3: intrinsics need 9 finite values"):
        Camera.from_K([1.0, 2.0], 320, 240, "frame 3")
    with pytest.raises(CameraError, match="frame 3: fx"):
        Camera.from_K(np.diag([-1.0, 1.0, 1.0]), 320, 240, "frame 3")


def test_the_principal_point_must_lie_inside_the_image():
    """A K of another image size (or in other units) puts it outside: refused wherever a K is read."""
    camera = Camera(width=320, height=240, fx=300.5, fy=301.25, cx=160.1, cy=119.9)
    with pytest.raises(
        CameraError, match=r"^frame 3: the principal point \(160\.1, 119\.9\) lies outside the 160x120 image$"
    ):
        Camera.from_K(camera.K, 160, 120, "frame 3")
    with pytest.raises(ValidationError, match="principal point"):
        Camera(cx=-1.0)


def test_from_K_names_values_that_are_no_numbers():
    with pytest.raises(
        CameraError, match=r"^frame 3: intrinsics need 9 finite values, got \[\[1\.0, 2\.0\], \[3\.0\]\]$"
    ):
        Camera.from_K([[1.0, 2.0], [3.0]], 320, 240, "frame 3")
    with pytest.raises(CameraError, match=r"^frame 3: intrinsics need 9 finite values, got K$"):
        Camera.from_K("K", 320, 240, "frame 3")


def test_verify_checks_each_stored_K_as_a_camera_of_its_image(tmp_path: Path):
    frames = make_frames(0, 2)
    K = frames[1].K.copy()  # noqa: N806
    K[0, 2] = 1000.0  # beyond the 64 px wide image
    frames[1] = dataclasses.replace(frames[1], K=K)
    init_dataset(tmp_path, CONFIG)
    write_shard(tmp_path, 0, frames, make_object_set_meta())
    problem = (
        "K is not a camera of its image in 1 frames "
        "(first: frame 1 K: the principal point (1000.0, 24.0) lies outside the 64x48 image)"
    )
    assert any(p.endswith(problem) for p in verify_dataset(tmp_path, progress=False))


def test_bop_scene_camera_entry_round_trip():
    camera = Camera()
    entry = camera.to_bop()
    assert entry == {"cam_K": [1066.778, 0.0, 312.9869, 0.0, 1067.487, 241.3109, 0.0, 0.0, 1.0]}
    # what scene_camera.json holds after a JSON round trip, plus the keys this project does not read
    stored = json.loads(json.dumps({**entry, "depth_scale": 0.1, "cam_R_w2c": [1, 0, 0, 0, 1, 0, 0, 0, 1]}))
    assert Camera.from_bop(stored, 640, 480) == camera
    with pytest.raises(CameraError, match="scene_camera.json: a camera entry needs cam_K"):
        Camera.from_bop({"depth_scale": 0.1}, 640, 480)


def test_bop_camera_json_round_trip():
    camera = Camera().scaled(320, 240)
    content = camera.to_bop_camera_json(depth_scale=0.1)
    # the keys, order and types BOP's camera.json has
    assert list(content) == ["cx", "cy", "depth_scale", "fx", "fy", "height", "width"]
    assert content == {
        "cx": camera.cx,
        "cy": camera.cy,
        "depth_scale": 0.1,
        "fx": camera.fx,
        "fy": camera.fy,
        "height": 240,
        "width": 320,
    }
    assert Camera.from_bop_camera_json(json.loads(json.dumps(content))) == camera
    assert "depth_scale" not in camera.to_bop_camera_json()
    with pytest.raises(CameraError, match="camera_uw.json needs the keys"):
        Camera.from_bop_camera_json({"fx": 1.0}, "camera_uw.json")
    with pytest.raises(CameraError, match="camera.json: height"):
        Camera.from_bop_camera_json({**content, "height": -1})


def test_projection_equals_the_pinhole_formula_and_opencv():
    rng = np.random.default_rng(4)
    camera = Camera(width=320, height=240, fx=300.5, fy=301.25, cx=160.1, cy=119.9)
    points = rng.uniform(-0.1, 0.1, (20, 3))
    rvec, t = np.array([0.3, -0.2, 0.1]), np.array([0.05, -0.02, 0.9])
    R = cv2.Rodrigues(rvec)[0]
    cam = points @ R.T + t
    by_hand = np.c_[camera.fx * cam[:, 0] / cam[:, 2] + camera.cx, camera.fy * cam[:, 1] / cam[:, 2] + camera.cy]
    np.testing.assert_allclose(camera.project(points, R, t), by_hand, atol=1e-9)
    np.testing.assert_allclose(camera.project(points, R, t), project_points(points, R, t, camera.K), atol=0)
    np.testing.assert_allclose(
        camera.project(points, R, t), cv2.projectPoints(points, rvec, t, camera.K, None)[0][:, 0]
    )
