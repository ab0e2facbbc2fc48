"""Shared fixtures: the real YCB-V data in ../shared (tests that need it skip, saying why, where it is absent)."""

from pathlib import Path

import pytest
import trimesh

from datagen.format.objects import POSECNN_SYMMETRIC_IDS, ObjectSetMeta
from datagen.objects import ObjectSet, make_object_model

SHARED_YCBV = Path(__file__).resolve().parents[1].parent / "shared" / "ycbv"


@pytest.fixture(scope="session")
def ycbv_dir() -> Path:
    if not SHARED_YCBV.is_dir():
        pytest.skip(f"real YCB-V reference data not found at {SHARED_YCBV} (../shared beside the repository)")
    return SHARED_YCBV


@pytest.fixture(scope="session")
def ycbv_models_dir(ycbv_dir: Path) -> Path:
    models = ycbv_dir / "models_bop_textured"
    if not (models / "models_info.json").is_file():
        pytest.skip(f"textured YCB-V BOP models not found at {models}")
    return models


def box_object_meta(obj_ids: tuple[int, ...]) -> ObjectSetMeta:
    """A small object set of boxes (sizes differ by id; PoseCNN's symmetric ids count as symmetric), no files needed."""
    objects = tuple(
        make_object_model(
            i,
            f"box{i}",
            trimesh.creation.box(extents=(0.04 + 0.01 * i, 0.06, 0.1)),
            symmetric=i in POSECNN_SYMMETRIC_IDS,
        )
        for i in obj_ids
    )
    return ObjectSet(objects).meta()
