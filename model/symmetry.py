"""Object symmetries (numpy): the one discretisation of BOP ``models_info`` symmetry annotations, used
by the object set (training, checkpoints) and by the evaluation (docs/architecture.md#conventions).

A symmetry set is [S,4,4] model-frame transforms, translation in mm, identity first:

- discrete: identity + every ``symmetries_discrete`` 4x4 (row-major list, t in mm);
- continuous ``{axis, offset}``: rotations by ``i * 2pi/n`` (i = 1..n-1) about the axis through
  ``offset`` (``t = offset - R offset``);
- combined: every continuous step composed after every discrete symmetry (the BOP toolkit's
  ``misc.get_symmetry_transformations`` order).

``n`` is either given (``n_continuous_steps``; training uses a coarse 36) or follows the BOP'19 rule
``n = ceil(pi / max_sym_disc_step)``: ``max_sym_disc_step`` is the largest displacement of a surface
point between two neighbouring steps relative to the object diameter (a point at radius d/2 moves
(d/2) * 2pi/n <= step * d), so BOP's 0.01 gives n = 315 steps of ~0.02 rad. Step 0 (the identity) is
kept, as the current toolkit does.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

BOP_MAX_SYM_DISC_STEP = 0.01


def axis_angle_matrix(axis, angle: float) -> np.ndarray:
    """Rotation by ``angle`` (rad) about ``axis`` (any length, 3 values): Rodrigues' formula -> [3,3] float64."""
    axis = np.asarray(axis, np.float64).reshape(3)
    axis = axis / np.linalg.norm(axis)
    x, y, z = axis
    kx = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(angle) * kx + (1.0 - np.cos(angle)) * (kx @ kx)


def symmetry_transforms(model_info: Mapping, n_continuous_steps: int | None = None,
                        max_sym_disc_step: float = BOP_MAX_SYM_DISC_STEP) -> np.ndarray:
    """BOP ``models_info`` entry -> [S,4,4] float64 symmetry transforms (see the module docstring)."""
    disc = [np.eye(4)]
    for sym in model_info.get("symmetries_discrete", []) or []:
        disc.append(np.asarray(sym, dtype=np.float64).reshape(4, 4))
    conts = model_info.get("symmetries_continuous", []) or []
    if not conts:
        return np.stack(disc)
    n = int(n_continuous_steps) if n_continuous_steps is not None else int(np.ceil(np.pi / max_sym_disc_step))
    steps = [np.eye(4)]
    for sym in conts:
        offset = np.asarray(sym.get("offset", [0.0, 0.0, 0.0]), np.float64).reshape(3)
        for i in range(1, n):
            T = np.eye(4)
            T[:3, :3] = axis_angle_matrix(sym["axis"], i * 2.0 * np.pi / n)
            T[:3, 3] = offset - T[:3, :3] @ offset
            steps.append(T)
    return np.stack([c @ d for d in disc for c in steps])
