"""Packaging and layering: a real wheel in a fresh venv runs the tools; yolopose never imports the renderer."""

import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_yolopose_imports_only_the_contract_layer():
    code = (
        "import yolopose.model, yolopose.train, yolopose.evaluate, yolopose.predict, yolopose.export, yolopose.cli;"
        "import sys; print('trimesh' in sys.modules, 'pyrender' in sys.modules)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert result.stdout.strip() == "False False"


def test_contract_layer_imports_no_renderer():
    modules = "datagen.format.shards, datagen.format.verify, datagen.format.summary, datagen.format.realism"
    code = f"import {modules}, sys; print('trimesh' in sys.modules, 'pyrender' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert result.stdout.strip() == "False False"


@pytest.fixture(scope="module")
def wheel_venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv with the project installed from a wheel (dependencies come from the system site-packages)."""
    base = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", base / "dist", ROOT],
        check=True,
        cwd=base,  # the build leaves nothing in the repository
    )
    wheels = list((base / "dist").glob("yolopose-*.whl"))
    assert len(wheels) == 1
    venv.create(base / "venv", system_site_packages=True, with_pip=False)
    python = base / "venv" / "bin" / "python"
    subprocess.run([python, "-m", "pip", "install", "-q", "--no-deps", "--no-index", wheels[0]], check=True)
    return base / "venv"


@pytest.mark.slow
def test_wheel_install_generates_and_trains_from_another_folder(wheel_venv: Path, tmp_path: Path):
    env = {**os.environ, "PYTHONPATH": ""}
    where = subprocess.run(
        [wheel_venv / "bin" / "python", "-c", "import datagen, yolopose; print(datagen.__file__, yolopose.__file__)"],
        capture_output=True, text=True, check=True, cwd=tmp_path, env=env,
    )  # fmt: skip
    assert all(str(wheel_venv) in path for path in where.stdout.split()), where.stdout
    subprocess.run(
        [wheel_venv / "bin" / "datagen", "generate", "out", "--sequences", "1", "--frames-per-sequence", "2",
         "--width", "160", "--height", "120"],
        check=True, cwd=tmp_path, env=env,
    )  # fmt: skip
    assert (tmp_path / "out" / "manifest.json").is_file()
    subprocess.run(
        [wheel_venv / "bin" / "yolopose", "train", "small", "data.sources.0.path=out", "schedule.epochs=1",
         "schedule.lr_drop_epochs=[1]", "loader.batch_size=2", "run.dir=run", "run.progress=false"],
        check=True, cwd=tmp_path, env=env,
    )  # fmt: skip
    assert (tmp_path / "run" / "last.pt").is_file()
