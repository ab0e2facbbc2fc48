"""The synthetic data generator and the importers: datasets of shards (`datagen.format`) for yolopose.

The generator's flow, one folder or module per stage, in the order a frame passes through them:

1. `objects`: the object set (BOP meshes, or the built-in stand-ins of `standins`), with keypoints and metadata.
2. `scenes`: a sequence's world (`record`) drawn from its settings (`config`) by `sampling`: `placement`, `physics`
   and `appearance`, then the camera's `trajectory` through it.
3. `rendering`: each frame's color, depth and masks (`renderer`, on the OpenGL `backend` with patched `shaders`).
4. `labels`: the frame's labels (poses, boxes, keypoints, visibility) from the scene and its render.
5. `sequence`: one scene rendered and labelled along its trajectory, a pure function of (seed, scene_id).
6. `generate`: the dataset: sequences written as shards by worker processes, resumable from the manifest.

Beside them: `importing` (what every import shares: options, errors, the shard-writing pipeline), `bop` (BOP
datasets in, and out by export) and `ycbv` (native YCB-Video in), both built on `importing`; `format` (the shard
contract that yolopose reads). The command line is `cli` (with `cli_bop`, `cli_ycbv`); `cache` keeps per-mesh
analyses, `preview` draws contact sheets, `workers` sizes process pools.
"""
