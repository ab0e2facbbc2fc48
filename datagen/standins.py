"""Built-in stand-ins for the 21 YCB-V objects, so everything runs on a fresh machine without downloads.

Each stand-in is a primitive (box, cylinder, ellipsoid, bowl) with the real object's BOP id, name, extents and
symmetries (datagen/assets/ycbv_standins.json) and a procedural texture, built here from code at load time (meshes
and entries only: `datagen.objects.builtin_object_set` makes them an object set).
Real work uses the BOP YCB-V models: point `--objects` at a BOP models directory instead.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from functools import lru_cache
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from datagen.format.objects import ObjectSetError

STANDINS_JSON = Path(__file__).resolve().parent / "assets" / "ycbv_standins.json"
TEXTURE_SIZE = 256
SHAPES = ("box", "cylinder_z", "cylinder_y", "ellipsoid", "bowl")


def _unit_primitive(shape: str) -> trimesh.Trimesh:
    """A primitive inside the unit cube [-0.5, 0.5]^3, to be scaled to the object's extents."""
    if shape == "box":
        # Subdivided so the texture's planar mapping has enough vertices to look like printed packaging.
        return trimesh.creation.box(extents=(1.0, 1.0, 1.0)).subdivide().subdivide()
    if shape == "cylinder_z":
        return trimesh.creation.cylinder(radius=0.5, height=1.0, sections=48)
    if shape == "cylinder_y":
        mesh = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=32)
        mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        return mesh
    if shape == "ellipsoid":
        return trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    if shape == "bowl":
        # A thin-walled bowl revolved from its (radius, height) profile: narrow foot, wide open rim.
        profile = [[0.0, 0.0], [0.3, 0.0], [0.5, 1.0], [0.44, 1.0], [0.26, 0.12], [0.0, 0.12]]
        return trimesh.creation.revolve(profile, sections=48)
    raise ObjectSetError(f"unknown stand-in shape {shape!r}; choose one of {SHAPES}")


def procedural_texture(colour: Iterable[int], seed: int, size: int = TEXTURE_SIZE) -> Image.Image:
    """A packaging-like texture: base colour, noise, stripes and one label patch that breaks visual symmetry."""
    rng = np.random.default_rng(seed)
    base = np.asarray(list(colour), np.float32)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    image = np.broadcast_to(base, (size, size, 3)).copy()
    stripe_freq = rng.uniform(3, 9)
    stripes = 0.5 + 0.5 * np.sin(2 * np.pi * (stripe_freq * yy + rng.uniform()))
    image *= (0.75 + 0.25 * stripes)[..., None]
    accent = rng.uniform(0, 255, 3).astype(np.float32)
    x0, y0 = rng.uniform(0.05, 0.45, 2)
    patch = (xx > x0) & (xx < x0 + 0.3) & (yy > y0) & (yy < y0 + 0.25)
    image[patch] = accent
    image += rng.normal(0, 6, image.shape).astype(np.float32)
    return Image.fromarray(np.clip(image, 0, 255).astype(np.uint8))


def _cylindrical_uv(vertices: np.ndarray) -> np.ndarray:
    """Cylindrical UVs about z: u from the azimuth, v from the height. Cheap and good enough for stand-ins."""
    centred = vertices - vertices.mean(axis=0)
    u = (np.arctan2(centred[:, 1], centred[:, 0]) / (2 * np.pi)) + 0.5
    height = np.ptp(vertices[:, 2]) or 1.0
    v = (vertices[:, 2] - vertices[:, 2].min()) / height
    return np.stack([u, v], axis=1)


def standin_mesh(shape: str, size_m: np.ndarray, colour: Iterable[int], seed: int) -> trimesh.Trimesh:
    """A textured stand-in mesh in metres with its bounding-box centre at the origin."""
    mesh = _unit_primitive(shape)
    mesh.apply_scale(np.asarray(size_m, np.float64) / mesh.extents)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    material = trimesh.visual.material.SimpleMaterial(image=procedural_texture(colour, seed))
    mesh.visual = trimesh.visual.TextureVisuals(
        uv=_cylindrical_uv(mesh.vertices), image=material.image, material=material
    )
    return mesh


@lru_cache(maxsize=1)
def standin_entries() -> dict[int, dict]:
    """The stand-ins' entries of the asset file by obj_id: name, shape, size_mm, colour and BOP symmetries."""
    raw = json.loads(STANDINS_JSON.read_text())
    return {int(o["obj_id"]): o for o in raw["objects"]}
