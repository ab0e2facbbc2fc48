"""The CPU recipe's data: generated sequences rendered at the model input size (docs/training.md, "A CPU recipe that
generalizes"). One home for its generator settings, used by the demo, benchmarks/generalize.py and the studies.

Training and held-out sets differ in their seed: other arrangements, lights and camera paths, same objects. The
held-out set is many short sequences (HELD_OUT_SEQUENCES x HELD_OUT_FRAMES): its figures come with a bootstrap
interval over the sequences (yolopose.evaluate.intervals), and consecutive frames of one sequence tell little apart.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from pydantic import Field

from datagen.format.atomic import write_text_atomic
from datagen.format.camera import Camera
from datagen.format.config import StrictConfig
from datagen.generate import GeneratorConfig, generate_dataset
from datagen.scenes.config import SceneConfig
from yolopose.config import builtin_config, load_config_tree

CPU_INPUT_HW = tuple(load_config_tree(builtin_config("cpu"))["model"]["input_size"])
TRAIN_SEED = 0
HELD_OUT_SEED = 1
# Many arrangements, few frames each: the interval resamples whole sequences, and a sequence's frames are alike.
HELD_OUT_SEQUENCES = 32
HELD_OUT_FRAMES = 4
GENERATION_RECORD = "generation.json"


class RecipeData(StrictConfig):
    """How the recipe's sequences are generated (defaults: the committed recipe)."""

    objects: str = Field("builtin", description="'builtin' for the stand-ins, else a BOP models directory")
    obj_ids: list[int] | None = None
    frames_per_sequence: int = Field(20, gt=0)
    # Rendered at the CPU recipe's input size (cpu.yaml model.input_size): no pixel is rendered to be resized away.
    width: int = Field(CPU_INPUT_HW[1], gt=0)
    height: int = Field(CPU_INPUT_HW[0], gt=0)
    # Fewer, closer objects: larger in the image, so keypoints carry more pixels
    # (docs/experiments/2026-12-24-cpu-recipe-from-scratch.md, run rA).
    objects_per_scene: tuple[int, int] = (2, 4)
    distractors_per_scene: tuple[int, int] = (0, 2)
    camera_distance: tuple[float, float] = (0.45, 0.9)

    def generator_config(self, sequences: int, seed: int, workers: int = 1) -> GeneratorConfig:
        return GeneratorConfig(
            objects=self.objects,
            obj_ids=self.obj_ids,
            num_sequences=sequences,
            frames_per_sequence=self.frames_per_sequence,
            sequences_per_shard=max(1, sequences // max(1, workers)),
            seed=seed,
            camera=Camera().scaled(self.width, self.height),
            scene=SceneConfig(
                objects_per_scene=self.objects_per_scene,
                distractors_per_scene=self.distractors_per_scene,
                camera_distance=self.camera_distance,
            ),
        )


class StudyRecipeData(RecipeData):
    """The recipe's scenes as a study generates them (its counts and seeds in the subclass): its held-out sequences
    may be shorter than its training ones, so that many of them give the intervals many independent units."""

    test_frames_per_sequence: int | None = Field(None, gt=0, description="None: frames_per_sequence")

    @property
    def test_frames(self) -> int:
        return self.test_frames_per_sequence or self.frames_per_sequence

    def recipe(self, frames_per_sequence: int) -> RecipeData:
        """These generator settings as a RecipeData of sequences of `frames_per_sequence` frames."""
        settings = self.model_dump(include=set(RecipeData.model_fields))
        return RecipeData(**settings | {"frames_per_sequence": frames_per_sequence})


def generate_recipe_data(
    recipe: RecipeData, out: Path, sequences: int, seed: int, *, workers: int = 1, progress: bool = True
) -> float:
    """Generate (or resume) one dataset; returns the seconds generation took, recorded so a rerun reports them too."""
    record = Path(out) / GENERATION_RECORD
    if record.is_file():
        return float(json.loads(record.read_text())["seconds"])
    start = time.monotonic()
    generate_dataset(recipe.generator_config(sequences, seed, workers), Path(out), workers=workers, progress=progress)
    seconds = time.monotonic() - start
    write_text_atomic(record, json.dumps({"seconds": seconds}) + "\n")
    return seconds


def generate_held_out(
    recipe: RecipeData,
    out: Path,
    sequences: int = HELD_OUT_SEQUENCES,
    *,
    workers: int = 1,
    progress: bool = True,
) -> float:
    """Generate (or resume) the held-out set: `sequences` short sequences of HELD_OUT_FRAMES frames, HELD_OUT_SEED."""
    short = recipe.model_copy(update={"frames_per_sequence": HELD_OUT_FRAMES})
    return generate_recipe_data(short, out, sequences, HELD_OUT_SEED, workers=workers, progress=progress)
