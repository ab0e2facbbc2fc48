"""The shard contract: everything both the generator and the trainer read, with no rendering dependencies.

Object metadata and keypoint layout (objects), camera, numpy geometry, codecs, atomic IO, the shard schema, writer,
reader and manifest (shards), the label rules (label_rules), verify, summary and the CLI scaffold (cli). `datagen`'s
meshes, scenes and renderer build on it; `yolopose` imports only this layer (tests/test_packaging.py), so training
needs neither trimesh nor pyrender.
"""
