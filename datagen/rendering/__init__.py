"""Rendering: a `datagen.scenes.record.Scene` seen through a `datagen.format.camera.Camera`.

- `renderer`: `Renderer` (color, depth, amodal and visible masks of one frame), `RendererPool` (one per image size).
- `backend`: the headless OpenGL platform (EGL or OSMesa), chosen and probed before pyrender loads.
- `shaders`: pyrender's shader text, patched (cheaper shadow lookup, object codes, tone curve).
- `pose_render`: `ObjectMeshes`, the depth of objects at given poses for BOP's VSD (`yolopose evaluate --models`).
"""
