"""Rigid-body settling with PyBullet: objects placed or dropped onto the table come to rest in contact with it and with
each other (leaning, stacked), like CosyPose's and BlenderProc's physics-based scenes.

Collision geometry is a convex decomposition of each mesh (PyBullet's built-in V-HACD), computed once per mesh
content and parameters and kept in the content-addressed cache (datagen.cache); a mesh that is already convex (a
watertight mesh filling its hull, e.g. most stand-ins) is its own convex hull. Each scene gets a fresh DIRECT-mode
(headless) physics client with a fixed time step and deterministic pair ordering, and bodies are always created in the
same order, so the final poses are a pure function of the inputs on a given installation (what byte-identical resume
needs). The body frame is the object's frame shifted to its centre of mass (PyBullet reports poses of that frame).
"""

from __future__ import annotations

import ctypes
import math
import os
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from importlib.metadata import version
from pathlib import Path
from types import ModuleType

import numpy as np
import trimesh
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.transform import Rotation

from datagen.cache import cached_file, mesh_digest
from datagen.scenes.config import PhysicsConfig

# V-HACD settings: resolution (voxels) trades accuracy for time (seconds to tens of seconds per YCB-V mesh, once).
VHACD_PARAMS = {"resolution": 50_000, "maxNumVerticesPerCH": 32, "concavity": 0.0025}
_DECOMPOSITION_VERSION = 5  # bump when _decompose changes: part of the cache key


def _fibonacci_sphere(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


_HULL_DIRECTIONS = np.vstack([np.eye(3), -np.eye(3), _fibonacci_sphere(250)])  # at most 256 vertices per part
DENSITY = 500.0  # kg/m^3, the same for all bodies: settling depends on mass ratios only
_CONVEX_VOLUME_RATIO = 0.97  # a watertight mesh filling this much of its hull is treated as convex
_TABLE_THICKNESS = 0.05  # metres: the table top is a static box whose top face is z = 0
_FALLEN_BELOW = -0.02  # metres: a centre of mass this far below the table top has left it


@dataclass(frozen=True)
class CollisionShape:
    """A body's collision geometry in its own frame: a V-HACD OBJ file of convex parts, or one convex vertex set."""

    center_of_mass: np.ndarray  # (3,) in the object frame
    mass: float
    obj_file: str | None = None
    vertices: np.ndarray | None = None


@contextmanager
def _quiet_stdio() -> Iterator[None]:
    """Silence C-level prints on fds 1 and 2 (PyBullet's import banner on stderr, V-HACD's progress on stdout), which
    would corrupt CLI output; Python-level errors still propagate as exceptions."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), 1)
            os.dup2(devnull.fileno(), 2)
            try:
                yield
            finally:
                _libc_fflush()
    finally:
        for fd, copy in zip((1, 2), saved, strict=True):
            os.dup2(copy, fd)
            os.close(copy)


def _libc_fflush() -> None:
    # C stdio buffers what PyBullet prints; flush it while fd 1 still points to /dev/null.
    ctypes.CDLL(None).fflush(None)


@lru_cache(maxsize=1)
def _bullet() -> ModuleType:
    with _quiet_stdio():
        import pybullet

    return pybullet


def _engine_key() -> dict:
    return {
        "pybullet": version("pybullet"),
        "trimesh": version("trimesh"),
        "vhacd": VHACD_PARAMS,
        "v": _DECOMPOSITION_VERSION,
    }


def _is_convex(mesh: trimesh.Trimesh) -> bool:
    return bool(mesh.is_watertight) and float(mesh.volume) >= _CONVEX_VOLUME_RATIO * float(mesh.convex_hull.volume)


def _decompose(mesh: trimesh.Trimesh) -> bytes:
    """The mesh's convex parts as OBJ text (one `o` group per part, which PyBullet loads as a compound)."""
    if _is_convex(mesh):
        return trimesh.exchange.obj.export_obj(mesh.convex_hull, include_normals=False).encode()
    with tempfile.TemporaryDirectory(prefix="datagen-vhacd-") as tmp:
        source, target = Path(tmp) / "in.obj", Path(tmp) / "out.obj"
        plain = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        source.write_text(trimesh.exchange.obj.export_obj(plain, include_normals=False))
        with _quiet_stdio():
            _bullet().vhacd(str(source), str(target), str(Path(tmp) / "log.txt"), **VHACD_PARAMS)
        if not target.is_file() or target.stat().st_size == 0:
            raise RuntimeError("V-HACD produced no convex parts")
        parts = [_snap_to_surface(v, mesh.vertices) for v in read_obj_parts(target.read_text()) if len(v) >= 4]
    lines = []
    offset = 1
    for k, hull in enumerate(parts):
        lines.append(f"o convex_{k}")
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in hull.vertices]
        lines += [f"f {a + offset} {b + offset} {c + offset}" for a, b, c in hull.faces]
        offset += len(hull.vertices)
    return ("\n".join(lines) + "\n").encode()


def read_obj_parts(text: str) -> list[np.ndarray]:
    """The vertices (n, 3) of each `o` group of an OBJ text (V-HACD's and our decompositions: one group per part)."""
    parts: list[list[list[float]]] = []
    for line in text.splitlines():
        if line.startswith("o ") or (line.startswith("v ") and not parts):
            parts.append([])
        if line.startswith("v "):
            parts[-1].append([float(x) for x in line.split()[1:4]])
    return [np.asarray(p, np.float64) for p in parts if p]


def _snap_to_surface(part_vertices: np.ndarray, mesh_vertices: np.ndarray) -> trimesh.Trimesh:
    """The hull of the mesh's own vertices inside a V-HACD part (within one voxel of it): V-HACD's voxel hulls stand
    up to a voxel (1-3 mm on YCB-V) proud of the surface, which would leave that gap under every resting object."""
    part = ConvexHull(part_vertices)
    voxel = float(np.cbrt(np.prod(np.ptp(mesh_vertices, axis=0)) / VHACD_PARAMS["resolution"]))
    inside = np.max(mesh_vertices @ part.equations[:, :3].T + part.equations[:, 3], axis=1) <= voxel
    points = mesh_vertices[inside]
    if len(points) > _HULL_DIRECTIONS.shape[0]:  # few vertices keep collisions cheap: the extremes along fixed
        points = points[np.unique(np.argmax(points @ _HULL_DIRECTIONS.T, axis=0))]  # directions, so faces stay put
    try:
        return trimesh.Trimesh(points, ConvexHull(points).simplices, process=True).convex_hull
    except (QhullError, ValueError):  # too few or coplanar surface points: keep V-HACD's part
        return trimesh.Trimesh(part_vertices, part.simplices, process=True).convex_hull


_SHAPES: dict[str, CollisionShape] = {}


def object_collision_shape(mesh: trimesh.Trimesh) -> CollisionShape:
    """The cached convex decomposition of `mesh` with its centre of mass and mass (from the parts' volumes)."""
    digest = mesh_digest(mesh)
    if digest not in _SHAPES:
        path = cached_file("convex", {"mesh": digest, **_engine_key()}, ".obj", lambda: _decompose(mesh))
        hulls = [trimesh.convex.convex_hull(v) for v in read_obj_parts(path.read_text())]
        volumes = np.array([float(h.volume) for h in hulls])
        centres = np.stack([h.center_mass for h in hulls])
        volume = float(volumes.sum())
        com = (volumes @ centres) / volume if volume > 0 else centres.mean(axis=0)
        _SHAPES[digest] = CollisionShape(np.asarray(com, np.float64), DENSITY * max(volume, 1e-6), obj_file=str(path))
    return _SHAPES[digest]


def convex_collision_shape(mesh: trimesh.Trimesh) -> CollisionShape:
    """A convex body (a distractor primitive) as its own hull; nothing cached: it is cheap."""
    hull = mesh.convex_hull
    com = np.asarray(hull.center_mass, np.float64)
    return CollisionShape(com, DENSITY * float(hull.volume), vertices=hull.vertices)


def _convex_mesh_shape(pb: ModuleType, vertices: list[list[float]], **kwargs: object) -> int:
    """pb.createCollisionShape(GEOM_MESH, vertices=...) without its reference leak: pybullet increments the counts of
    the vertex list and of every vertex in it and never decrements them, so each scene's distractor hulls stayed
    alive for ever (about 11 KB a scene). Whatever references the call added are released again."""
    held = [vertices, *vertices]
    before = [sys.getrefcount(item) for item in held]
    collision = pb.createCollisionShape(pb.GEOM_MESH, vertices=vertices, **kwargs)
    after = [sys.getrefcount(item) for item in held]  # counted exactly as `before`: the difference is pybullet's
    for item, leaked in zip(held, np.subtract(after, before).tolist(), strict=True):
        for _ in range(leaked):
            ctypes.pythonapi.Py_DecRef(ctypes.py_object(item))
    return collision


def _pose_matrix(position: tuple, quaternion: tuple, center_of_mass: np.ndarray) -> np.ndarray:
    rotation = Rotation.from_quat(quaternion).as_matrix()
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = np.asarray(position) - rotation @ center_of_mass
    return pose


class Simulation:
    """One scene's physics world: a static table top of `table_size` (x, y) with its top face at z = 0."""

    def __init__(self, table_size: np.ndarray, config: PhysicsConfig) -> None:
        pb = self._pb = _bullet()
        self.config = config
        self.half_table = np.asarray(table_size, np.float64) / 2
        self._client = pb.connect(pb.DIRECT)
        pb.setPhysicsEngineParameter(
            fixedTimeStep=config.time_step, deterministicOverlappingPairs=1, physicsClientId=self._client
        )
        pb.setGravity(0.0, 0.0, -9.81, physicsClientId=self._client)
        half_extents = [float(self.half_table[0]), float(self.half_table[1]), _TABLE_THICKNESS / 2]
        table = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half_extents, physicsClientId=self._client)
        self._table = pb.createMultiBody(
            0.0, table, basePosition=[0.0, 0.0, -_TABLE_THICKNESS / 2], physicsClientId=self._client
        )
        self._dynamics(self._table)
        self._bodies: dict[int, CollisionShape] = {}  # body id -> its shape, in creation order
        self.steps = 0  # simulation steps taken, for cost reports

    def __enter__(self) -> Simulation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._client is not None:
            self._pb.disconnect(physicsClientId=self._client)
            self._client = None

    def _dynamics(self, body: int) -> None:
        self._pb.changeDynamics(
            body,
            -1,
            lateralFriction=self.config.friction,
            rollingFriction=self.config.rolling_friction,
            spinningFriction=self.config.rolling_friction,
            restitution=0.0,
            physicsClientId=self._client,
        )

    def add(self, shape: CollisionShape, world_from_obj: np.ndarray) -> int:
        """Create a body at `world_from_obj` (4x4 object pose), at rest; returns its id."""
        pb, com = self._pb, shape.center_of_mass
        frame = {"collisionFramePosition": (-com).tolist(), "physicsClientId": self._client}
        if shape.obj_file:
            collision = pb.createCollisionShape(pb.GEOM_MESH, fileName=shape.obj_file, **frame)
        else:
            collision = _convex_mesh_shape(pb, np.asarray(shape.vertices).tolist(), **frame)
        rotation = world_from_obj[:3, :3]
        body = pb.createMultiBody(
            shape.mass,
            collision,
            basePosition=(world_from_obj[:3, 3] + rotation @ com).tolist(),
            baseOrientation=Rotation.from_matrix(rotation).as_quat().tolist(),
            physicsClientId=self._client,
        )
        self._dynamics(body)
        self._bodies[body] = shape
        return body

    def remove(self, body: int) -> None:
        self._pb.removeBody(body, physicsClientId=self._client)
        del self._bodies[body]

    def pose(self, body: int) -> np.ndarray:
        """The body's current 4x4 object pose (world from object frame)."""
        position, quaternion = self._pb.getBasePositionAndOrientation(body, physicsClientId=self._client)
        return _pose_matrix(position, quaternion, self._bodies[body].center_of_mass)

    def positions(self) -> np.ndarray:
        """(n, 3) centres of mass of the bodies, in creation order."""
        pb = self._pb
        return np.array([pb.getBasePositionAndOrientation(b, physicsClientId=self._client)[0] for b in self._bodies])

    def top(self) -> float:
        """The highest point of all bodies (their bounding boxes), at least the table top."""
        tops = [self._pb.getAABB(b, physicsClientId=self._client)[1][2] for b in self._bodies]
        return max([0.0, *tops])

    def _on_table(self, body: int) -> bool:
        position, _ = self._pb.getBasePositionAndOrientation(body, physicsClientId=self._client)
        return position[2] > _FALLEN_BELOW and bool(np.all(np.abs(position[:2]) <= self.half_table))

    def _at_rest(self, body: int) -> bool:
        linear, angular = self._pb.getBaseVelocity(body, physicsClientId=self._client)
        return math.hypot(*linear) < self.config.linear_rest and math.hypot(*angular) < self.config.angular_rest

    def settle(self, check_every: int = 24) -> list[int]:
        """Step until every body rests (or max_steps); remove and return the bodies that fell off the table, still
        move at the end, or sank deeper than max_penetration into another body."""
        pb, removed, calm = self._pb, [], 0
        for _ in range(0, self.config.max_steps, check_every):
            for _ in range(check_every):
                pb.stepSimulation(physicsClientId=self._client)
            self.steps += check_every
            for body in [b for b in self._bodies if not self._on_table(b)]:
                self.remove(body)
                removed.append(body)
            calm = calm + 1 if all(self._at_rest(b) for b in self._bodies) else 0
            if calm >= 3:  # at rest over 3 checks in a row: not just a rocking body at its turning point
                break
        failed = {b for b in self._bodies if not self._at_rest(b)}
        for contact in pb.getContactPoints(physicsClientId=self._client):
            a, b, distance = contact[1], contact[2], contact[8]
            if distance < -self.config.max_penetration:
                failed.add(max(a, b) if self._table not in (a, b) else (b if a == self._table else a))
        for body in sorted(failed):
            self.remove(body)
            removed.append(body)
        return removed
