"""Shared fixtures: the real YCB-V data in ../shared (tests that need it skip, saying why, where it is absent)."""

from pathlib import Path

import pytest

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
