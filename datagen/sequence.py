"""One rendered, labeled sequence: a pure function of (dataset seed, scene_id).

The RNG `default_rng(SeedSequence([seed, scene_id]))` draws the scene first (its objects from the dataset-wide balanced
rotation of `datagen.scenes.sampling.balanced_objects`, also keyed by (seed, scene_id)), then the camera trajectory (a
fixed number of draws: n_frames only sets how densely the same arc is sampled), so reruns reproduce every frame.
Image ids are 0-based frame indices within the sequence (im_id = i for the i-th frame).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from datagen.format.shards import Frame
from datagen.labels import compute_labels
from datagen.objects import ObjectSet
from datagen.rendering.renderer import Renderer
from datagen.scenes.config import SceneConfig
from datagen.scenes.sampling import sample_scene
from datagen.scenes.trajectory import camera_trajectory


def sequence_rng(seed: int, scene_id: int) -> np.random.Generator:
    """The generator a sequence draws everything from (the seeding contract of docs/architecture.md)."""
    return np.random.default_rng(np.random.SeedSequence([seed, scene_id]))


def render_sequence(
    objects: ObjectSet,
    scene_config: SceneConfig,
    renderer: Renderer,
    seed: int,
    scene_id: int,
    n_frames: int,
    *,
    min_visib_fract: float = 0.1,
    with_depth: bool = False,
    with_masks: bool = False,
) -> Iterator[Frame]:
    """Sample one scene and camera arc and yield its n_frames labeled frames (im_id 0 .. n_frames - 1), all through
    the renderer's camera."""
    if seed < 0 or scene_id < 0:
        raise ValueError(f"seed and scene_id must be non-negative, got seed={seed}, scene_id={scene_id}")
    rng = sequence_rng(seed, scene_id)
    scene = sample_scene(objects, scene_config, rng, balance=(seed, scene_id))
    trajectory = camera_trajectory(scene, scene_config, n_frames, rng)
    camera = renderer.camera
    renderer.set_scene(scene)
    for im_id, world_from_cam in enumerate(trajectory):
        output = renderer.render(world_from_cam)
        labels, mask_visib = compute_labels(scene, world_from_cam, camera, output, min_visib_fract)
        yield Frame(
            image=output.color,
            K=camera.K,
            scene_id=int(scene_id),
            im_id=im_id,
            labels=labels,
            depth=output.depth if with_depth else None,
            mask_visib=mask_visib if with_masks else None,
        )
