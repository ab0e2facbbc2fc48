"""Memory over long generator runs: no Python objects kept per scene, the heap trimmed after each sequence
without changing a byte of the output. The RSS itself is measured by `benchmarks/datagen_bench.py --rss-sequences`."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from datagen import generate
from datagen.scenes.config import PhysicsConfig
from datagen.scenes.physics import Simulation, _convex_mesh_shape, convex_collision_shape
from tests.test_generate import assert_same_dataset, tiny_config


def test_convex_shapes_keep_no_reference_to_their_vertices():
    """pybullet's createCollisionShape(vertices=...) alone leaks a reference to the list and to each vertex."""
    vertices = convex_collision_shape(trimesh.creation.box(extents=(0.05, 0.06, 0.07))).vertices.tolist()
    counts = [sys.getrefcount(item) for item in [vertices, *vertices]]
    with Simulation(np.array([1.0, 1.0]), PhysicsConfig()) as sim:
        collision = _convex_mesh_shape(sim._pb, vertices, physicsClientId=sim._client)
        assert collision >= 0
    assert [sys.getrefcount(item) for item in [vertices, *vertices]] == counts


def test_heap_trim_after_each_sequence_changes_no_output(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    config = tiny_config()
    monkeypatch.setattr(generate, "release_freed_memory", lambda: None)
    generate.generate_dataset(config, tmp_path / "untrimmed", progress=False)
    trims = []
    monkeypatch.undo()
    release = generate.release_freed_memory
    monkeypatch.setattr(generate, "release_freed_memory", lambda: trims.append(release()))
    generate.generate_dataset(config, tmp_path / "trimmed", progress=False)
    assert len(trims) == config.num_sequences
    assert_same_dataset(tmp_path / "untrimmed", tmp_path / "trimmed")
