"""An object's symmetry transforms from its BOP models_info entry, as bop_toolkit's MSSD / MSPD use them.

The set holds the identity, each of `symmetries_discrete` (4x4, translation in mm), and every
`symmetries_continuous` rotation (about `axis` through `offset`, mm) sampled so that the vertex farthest from the
axis, at most half the diameter away, moves by at most `max_step` of the diameter between neighbouring samples:
ceil(pi / max_step) rotations, 315 at BOP's 0.01. With both kinds, each discrete transform is followed by each
sampled rotation. Transforms map model points to model points, `x -> R x + t` (metres here), so a ground-truth pose
`(R_gt, t_gt)` has the equivalent poses `(R_gt R, R_gt t + t_gt)`.

ObjectSetMeta keeps every object's models_info entry (shards, checkpoints), so the transforms need no meshes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from scipy.spatial.transform import Rotation

from datagen.format.objects import ObjectSetError, ObjectSetMeta, symmetries_from_models_info

# bop_toolkit's default (eval_calc_errors.py, eval_bop19_pose.py): a fraction of the object diameter.
MAX_SYM_DISC_STEP = 0.01


def symmetry_transforms(
    entry: Mapping, max_step: float = MAX_SYM_DISC_STEP, where: str = "models_info"
) -> tuple[np.ndarray, np.ndarray]:
    """(R (S, 3, 3), t (S, 3) metres) of a models_info entry; the identity comes first. `where` names the entry."""
    if not max_step > 0:
        raise ObjectSetError(f"{where}: the symmetry step must be positive, got {max_step}")
    discrete, continuous = symmetries_from_models_info(dict(entry), where)
    rotations, translations = [np.eye(3)], [np.zeros(3)]
    for transform in discrete:
        rotations.append(transform[:3, :3])
        translations.append(transform[:3, 3])
    disc_R, disc_t = np.array(rotations), np.array(translations)
    if not continuous:
        return disc_R, disc_t
    steps = math.ceil(math.pi / max_step)
    angles = np.arange(steps) * (2.0 * math.pi / steps)
    cont_R, cont_t = [], []
    for sym in continuous:
        axis = np.asarray(sym["axis"], np.float64)
        if axis.shape != (3,) or not np.linalg.norm(axis) > 0:
            raise ObjectSetError(f"{where}: a continuous symmetry axis must be 3 numbers, not all 0, got {sym['axis']}")
        R = Rotation.from_rotvec(angles[:, None] * (axis / np.linalg.norm(axis))).as_matrix()  # noqa: N806
        offset = np.asarray(sym["offset"], np.float64)
        cont_R.append(R)
        cont_t.append(offset - R @ offset)  # a rotation about the axis through `offset`
    cont_R, cont_t = np.concatenate(cont_R), np.concatenate(cont_t)  # noqa: N806
    # Every discrete transform followed by every sampled rotation: x -> Rc (Rd x + td) + tc.
    R = np.einsum("cij,djk->dcik", cont_R, disc_R).reshape(-1, 3, 3)  # noqa: N806
    t = (np.einsum("cij,dj->dci", cont_R, disc_t) + cont_t[None]).reshape(-1, 3)
    return R, t


def object_symmetry_transforms(
    meta: ObjectSetMeta, class_index: int, max_step: float = MAX_SYM_DISC_STEP
) -> tuple[np.ndarray, np.ndarray]:
    """symmetry_transforms of one object of a set (its stored models_info entry; none stored: the identity only)."""
    obj_id = int(meta.obj_ids[class_index])
    entry = meta.models_info.get(str(obj_id), {})
    return symmetry_transforms(entry, max_step, f"models_info of object {obj_id} ({meta.names[class_index]})")
