"""The table of the project's studies: each study by name, and the studies whose parts it consumes.

A study imports another only to consume its parts, and declares it (`Study.consumes`; `part_record` runs or
reads the part): query_analysis analyses the model that a keypoint_ablation part trained; the others consume none. The
console scripts (pyproject.toml) run each study module's `main`; the docs' command check takes their parsers here.
"""

from __future__ import annotations

from pipelines import datasize, keypoint_ablation, query_analysis, rotest_vs_epnp
from pipelines.study import Study

STUDIES: dict[str, Study] = {
    study.name: study for study in (datasize.STUDY, rotest_vs_epnp.STUDY, keypoint_ablation.STUDY, query_analysis.STUDY)
}
