"""Symmetry transformations of object models, exactly as bop_toolkit_lib.misc.get_symmetry_transformations."""

from __future__ import annotations

import math

import numpy as np

from .dataset import ModelInfo

MAX_SYM_DISC_STEP = 0.01  # eval_bop19_pose.py / eval_bop24_pose.py


def rotation_matrix(angle: float, axis: np.ndarray) -> np.ndarray:
    """[3, 3] rotation about `axis` (normalised here), same arithmetic as transformations.rotation_matrix."""
    sina, cosa = math.sin(angle), math.cos(angle)
    d = np.array(axis[:3], dtype=np.float64, copy=True)
    d /= math.sqrt(np.dot(d, d))
    R = np.diag([cosa, cosa, cosa])
    R += np.outer(d, d) * (1.0 - cosa)
    d *= sina
    R += np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])
    return R


def continuous_steps(max_sym_disc_step: float = MAX_SYM_DISC_STEP) -> int:
    """ceil(pi / step): 315 for the BOP default 0.01."""
    return int(np.ceil(np.pi / max_sym_disc_step))


def symmetry_transformations(info: ModelInfo,
                             max_sym_disc_step: float = MAX_SYM_DISC_STEP) -> tuple[np.ndarray, np.ndarray]:
    """(R [S, 3, 3], t [S, 3] mm) in the toolkit's order.

    Discrete set = identity + symmetries_discrete. Each continuous symmetry contributes n = ceil(pi/step) rotations
    R_i = rot(i * 2 pi / n, axis), t_i = -R_i offset + offset. The result is, for each discrete d and each continuous
    c: R = R_c R_d, t = R_c t_d + t_c (or the discrete set alone when there is no continuous symmetry).
    """
    disc_R = [np.eye(3)] + [np.asarray(s, np.float64).reshape(4, 4)[:3, :3] for s in info.symmetries_discrete]
    disc_t = [np.zeros(3)] + [np.asarray(s, np.float64).reshape(4, 4)[:3, 3] for s in info.symmetries_discrete]
    cont_R, cont_t = [], []
    n = continuous_steps(max_sym_disc_step)
    step = 2.0 * np.pi / n
    for sym in info.symmetries_continuous:
        offset = np.asarray(sym.offset, np.float64).reshape(3)
        for i in range(n):
            R = rotation_matrix(i * step, np.asarray(sym.axis, np.float64))
            cont_R.append(R)
            cont_t.append(-R.dot(offset) + offset)
    Rd, td = np.stack(disc_R), np.stack(disc_t)  # [D, 3, 3], [D, 3]
    if not cont_R:
        return Rd, td
    Rc, tc = np.stack(cont_R), np.stack(cont_t)  # [C, 3, 3], [C, 3]
    R = np.einsum("cij,djk->dcik", Rc, Rd).reshape(-1, 3, 3)  # discrete-major, as the toolkit's nested loops
    t = (np.einsum("cij,dj->dci", Rc, td) + tc[None]).reshape(-1, 3)
    return R, t
