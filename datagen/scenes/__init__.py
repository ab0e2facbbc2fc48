"""Scenes: what is in a sequence's world and where the camera moves through it.

- `config`: `SceneConfig` and its sections (appearance, pose prior, physics); every module below reads it.
- `record`: `Scene`, the plain-data record the renderer and the labels read (objects, distractors, surfaces, lights).
- `sampling`: `sample_scene`, one scene from a seeded RNG, in the generator's order of draws:
  - `placement`: which pose each object takes and where it stands (the pose prior, footprints, stacks, drops);
  - `physics`: PyBullet settling of the placed objects into contact;
  - `appearance`: lights, exposure and the textured table and room.
- `trajectory`: `camera_trajectory`, a sequence's arc of camera poses aimed at the scene.
"""
