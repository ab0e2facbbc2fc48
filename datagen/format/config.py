"""The base of every typed config in the project (datagen, yolopose, pipelines): one place for what "strict" means.

Unknown keys are errors (so `format_validation_error` in datagen.format.cli can name the nearest known key) and a
validated config is immutable (a config that reaches a run is the one that was checked and stored).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class StrictConfig(BaseModel):
    """The base of every typed config section: unknown keys are errors, values are immutable once validated."""

    model_config = ConfigDict(extra="forbid", frozen=True)
