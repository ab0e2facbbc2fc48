"""Cost of BOP's scores (yolopose.evaluate.bop_scores): per estimate of each error, and per test image.

    python -m benchmarks.bop_scores_bench [--repeats 5] [--images 20]

Inputs from ../shared: the 21 real YCB-V meshes (models_bop_textured) and the real YCB-Video frame 0001/000001 with
its depth (real_native; 4 objects, 640 x 480). Estimates are the frame's ground truth off by a few degrees and
millimetres. Printed: per object, MSSD and MSPD per estimate over the mesh vertices (what --models gives) and over
the 1500 sampled model points (the default); VSD per estimate (its two depth renders and the error); and the whole
scoring of one image (all three errors, matching, recall) as `yolopose evaluate --models` runs it.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from datagen.format.camera import Camera
from datagen.format.symmetry import object_symmetry_transforms
from datagen.rendering.pose_render import ObjectMeshes
from datagen.ycbv.native import NativePaths, read_meta
from yolopose.detections import ImageDetections
from yolopose.evaluate.bop_errors import mspd_error, mssd_error, vsd_errors
from yolopose.evaluate.bop_scores import BopImage, evaluate_bop

SHARED_YCBV = Path(__file__).resolve().parents[1].parent / "shared" / "ycbv"
MODELS_DIR = SHARED_YCBV / "models_bop_textured"


def native_frame(
    ycbv_dir: Path, video: str = "0001", frame: str = "000001"
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """obj_id, R, t (BOP model frames, metres), K and the depth (metres) of a real native YCB-Video frame of
    `ycbv_dir`/real_native, its poses moved into the BOP model frames with derived/'s native offsets."""
    paths = NativePaths(ycbv_dir / "real_native").frame("data", int(video), int(frame))
    meta = read_meta(paths.meta)
    offsets = json.loads((ycbv_dir / "derived" / "frame_offsets_gazebo_native_bop.json").read_text())["objects"]
    obj_id = meta.cls_indexes.astype(np.int64)
    # A native pose (R, t) is (R, t + R c) in the BOP model frame (c: the native bounding-box centre, mm).
    c = np.array([offsets[str(i)]["c_native_bbox_center_mm"] for i in obj_id]) / 1000.0
    t = meta.t + np.einsum("nij,nj->ni", meta.R, c)
    depth = cv2.imread(str(paths.depth), cv2.IMREAD_UNCHANGED) / meta.factor_depth
    return obj_id, meta.R, t, np.asarray(meta.K, np.float64), depth.astype(np.float32)


def perturbed(R: np.ndarray, t: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:  # noqa: N803
    """Poses off by a few degrees (0.05 rad per axis, normal) and millimetres (8 mm per axis), seeded."""
    rng = np.random.default_rng(seed)
    turn = Rotation.from_rotvec(rng.normal(size=(len(R), 3)) * 0.05).as_matrix()
    return turn @ R, t + rng.normal(size=t.shape) * 0.008


def median_s(run: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--images", type=int, default=20, help="copies of the real frame scored per timing")
    args = parser.parse_args()

    obj_id, R, t, K, depth = native_frame(SHARED_YCBV)  # noqa: N806
    R_e, t_e = perturbed(R, t, seed=1)  # noqa: N806
    with ObjectMeshes(MODELS_DIR, range(1, 22)) as meshes:
        meta = meshes.meta()
        print("per estimate, ms (median of repeats); MSSD / MSPD over the mesh vertices and the 1500 sampled points")
        print("obj_id  name                     vertices  symmetries  MSSD vert  MSPD vert  MSSD 1500  MSPD 1500")
        pose_R = Rotation.from_euler("xyz", [0.4, -0.3, 1.2]).as_matrix()  # noqa: N806
        pose_t = np.array([0.02, -0.01, 0.8])
        est_R, est_t = perturbed(pose_R[None], pose_t[None], seed=2)  # noqa: N806
        for c, i in enumerate(meta.obj_ids):
            sym = object_symmetry_transforms(meta, c)
            row = []
            for points in (meshes.vertices(int(i)), meta.model_points[c]):
                pair = (est_R[0], est_t[0], pose_R, pose_t)
                row.append(median_s(lambda p=points, q=pair, y=sym: mssd_error(*q, p, *y), args.repeats))
                row.append(median_s(lambda p=points, q=pair, y=sym: mspd_error(*q, K, p, *y), args.repeats))
            print(
                f"{int(i):6d}  {meta.names[c]:24s} {len(meshes.vertices(int(i))):8d}  {len(sym[0]):10d}  "
                + "  ".join(f"{v * 1000:9.2f}" for v in row)
            )

        n = len(obj_id)
        camera = Camera.from_K(K, 640, 480)
        meshes.render_depths(camera, obj_id, R, t)  # warm-up: the renderer and the meshes' GL buffers
        render_s = median_s(lambda: meshes.render_depths(camera, obj_id, R_e, t_e), args.repeats)
        gts = meshes.render_depths(camera, obj_id, R, t)
        ests = meshes.render_depths(camera, obj_id, R_e, t_e)
        diameters = {int(i): float(meta.diameters[meta.class_index([i])[0]]) for i in obj_id}
        error_s = median_s(
            lambda: [vsd_errors(ests[k], gts[k], depth, K, diameters[int(obj_id[k])]) for k in range(n)], args.repeats
        )
        print(
            f"VSD per estimate on the real frame ({n} objects, 640 x 480): render {render_s / n * 1000:.1f} ms per "
            f"pose (two poses per estimate: {2 * render_s / n * 1000:.1f} ms), error {error_s / n * 1000:.2f} ms"
        )

        images = [BopImage(1, k, K, 640, 480, obj_id, R, t, np.ones(n), depth) for k in range(args.images)]
        detections = [
            ImageDetections(1, k, obj_id.astype(np.int32), np.ones(n, np.float32), np.zeros((n, 4)),
                            R_e.astype(np.float32), t_e.astype(np.float32), np.zeros((n, 0, 2)))
            for k in range(args.images)
        ]  # fmt: skip
        for label, kwargs in (
            ("all three errors (--models, depth)", {"meshes": meshes}),
            ("MSSD + MSPD over the vertices (--models, no depth)", {"meshes": meshes, "vsd": False}),
            ("MSSD + MSPD over the sampled points (no --models)", {}),
        ):
            start = time.perf_counter()
            scores = evaluate_bop(images, detections, meta, **kwargs)
            per_image = (time.perf_counter() - start) / args.images
            print(
                f"per image, {label}: {per_image * 1000:.0f} ms ({n} estimates; AR_VSD {scores.ar['vsd']:.3f}, "
                f"AR_MSSD {scores.ar['mssd']:.3f}, AR_MSPD {scores.ar['mspd']:.3f})"
            )


if __name__ == "__main__":
    main()
