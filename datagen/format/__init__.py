"""The shard contract: everything both the generator and the trainer read, with no rendering dependencies.

Object metadata and keypoint layout, camera, numpy geometry, codecs, atomic IO, the shard schema, writer, reader and
manifest, verify and summary. `datagen`'s meshes, scenes and renderer build on it; `yolopose` imports only this layer
(tests/test_layering.py), so training needs neither trimesh nor pyrender.
"""
