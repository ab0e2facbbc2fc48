"""The rotation path in isolation: the labels determine the rotation (EPnP on the label keypoints of generated frames
recovers it), and RotEst with the pose loss alone learns rotations from ground-truth keypoints (no image)."""

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from datagen.format.camera import Camera
from datagen.format.shards import DatasetReader
from datagen.generate import GeneratorConfig, generate_dataset
from datagen.objects import load_object_set
from yolopose.model.geometry import project_points
from yolopose.model.losses import rotation_loss
from yolopose.model.rotest import RotEst

OBJ_IDS = [2, 3, 5, 10, 12]


def rotation_error_deg(R_a, R_b):
    cos = (np.trace(np.swapaxes(R_a, -1, -2) @ R_b, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


@pytest.mark.slow
def test_epnp_on_the_label_keypoints_of_generated_frames_recovers_the_label_rotation(tmp_path):
    config = GeneratorConfig(
        obj_ids=OBJ_IDS, num_sequences=2, frames_per_sequence=3, camera=Camera().scaled(160, 120), seed=3
    )
    generate_dataset(config, tmp_path / "data", progress=False)
    reader = DatasetReader(tmp_path / "data")
    keypoints_3d = reader.objects.keypoints_ibb.astype(np.float64)
    errors = []
    for i in range(len(reader)):
        _, _, K, labels = reader.labels(i)
        for j, c in enumerate(reader.objects.class_index(labels.obj_id)):
            _, rvec, _ = cv2.solvePnP(
                keypoints_3d[c],
                labels.keypoints_2d[j].astype(np.float64),
                K.astype(np.float64),
                None,
                flags=cv2.SOLVEPNP_EPNP,
            )
            errors.append(rotation_error_deg(cv2.Rodrigues(rvec)[0], labels.R[j].astype(np.float64)))
    assert len(errors) >= 12
    assert max(errors) < 0.5


def random_views(keypoints_3d, K, n, seed):
    """Classes, rotations and normalised projected IBB keypoints of n random poses 0.45-0.9 m in front of a 160 x 120
    camera (the CPU recipe's range), every object inside the view."""
    rng = np.random.default_rng(seed)
    classes = torch.as_tensor(rng.integers(0, len(keypoints_3d), n))
    R = torch.as_tensor(Rotation.random(n, random_state=seed).as_matrix(), dtype=torch.float32)
    z = rng.uniform(0.45, 0.9, n)
    t = torch.as_tensor(np.stack([rng.uniform(-0.2, 0.2, n) * z, rng.uniform(-0.15, 0.15, n) * z, z], 1))
    uv = project_points(keypoints_3d[classes], R, t.float(), K) / torch.tensor([160.0, 120.0])
    return classes, R, uv


def test_rotest_learns_rotations_from_ground_truth_keypoints_alone():
    """The CPU recipe's RotEst and the paper's PLoss / SLoss, no image: held-out median rotation error of
    non-symmetric objects falls from a random rotation's (~125 deg) to under 20 deg."""
    torch.manual_seed(0)
    meta = load_object_set("builtin", OBJ_IDS).meta()
    keypoints_3d = torch.as_tensor(meta.keypoints_ibb)
    points, symmetric = torch.as_tensor(meta.model_points), torch.as_tensor(meta.symmetric)
    K = torch.as_tensor(Camera().scaled(160, 120).K, dtype=torch.float32)
    train_c, train_R, train_uv = random_views(keypoints_3d, K, 20000, 0)
    test_c, test_R, test_uv = random_views(keypoints_3d, K, 1000, 1)
    rotest = RotEst(64, 128, 3, 0.0)
    optimizer = torch.optim.AdamW(rotest.parameters(), lr=1e-3, weight_decay=1e-4)

    def held_out_error():
        with torch.no_grad():
            errors = rotation_error_deg(rotest(test_uv.flatten(1))[1].numpy(), test_R.numpy())
        return float(np.median(errors[~symmetric[test_c].numpy()]))

    before = held_out_error()
    for _ in range(1500):
        i = torch.randint(0, len(train_c), (64,))
        loss = rotation_loss(rotest(train_uv[i].flatten(1))[1], train_R[i], points[train_c[i]], symmetric[train_c[i]])
        optimizer.zero_grad()
        loss.mean().backward()
        optimizer.step()
    assert before > 90
    assert held_out_error() < 20
