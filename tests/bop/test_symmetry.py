import numpy as np
from scipy.spatial.transform import Rotation

from bop_toolkit_oracle import symmetries as oracle_symmetries
from opformer_mf.bop.dataset import ContinuousSymmetry, ModelInfo
from opformer_mf.bop.symmetry import continuous_steps, rotation_matrix, symmetry_transformations


def _info(disc=(), cont=()):
    return ModelInfo(1, 100.0, np.zeros(3), np.ones(3), np.asarray(list(disc), np.float64).reshape(-1, 4, 4),
                     list(cont))


def test_no_symmetry_is_identity_only():
    R, t = symmetry_transformations(_info())
    assert R.shape == (1, 3, 3) and np.array_equal(R[0], np.eye(3)) and np.array_equal(t, np.zeros((1, 3)))


def test_discrete_symmetries_follow_identity():
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    flip[:3, 3] = [1.0, 2.0, 0.0]
    R, t = symmetry_transformations(_info([flip]))
    assert R.shape == (2, 3, 3)
    assert np.array_equal(R[1], flip[:3, :3]) and np.array_equal(t[1], flip[:3, 3])


def test_continuous_steps_is_315():
    assert continuous_steps(0.01) == 315 == int(np.ceil(np.pi / 0.01))


def test_rotation_matrix_matches_scipy():
    axis = np.array([0.3, -1.0, 2.0])
    R = rotation_matrix(0.7, axis)
    ref = Rotation.from_rotvec(0.7 * axis / np.linalg.norm(axis)).as_matrix()
    assert np.abs(R - ref).max() < 1e-12


def test_continuous_times_discrete_matches_toolkit_order():
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    flip[:3, 3] = [0.0, 3.0, -2.0]
    cont = ContinuousSymmetry(np.array([0.0, 0.0, 2.0]), np.array([1.0, -1.0, 0.0]))
    info = _info([flip], [cont])
    R, t = symmetry_transformations(info)
    ref = oracle_symmetries(info.to_json())
    assert R.shape == (630, 3, 3) and len(ref) == 630
    assert np.abs(R - np.stack([s["R"] for s in ref])).max() < 1e-13
    assert np.abs(t - np.stack([s["t"].reshape(3) for s in ref])).max() < 1e-12
    # Every transformation maps the offset axis onto itself (rotation about a line through `offset`).
    p_on_axis = cont.offset + 5.0 * cont.axis
    cont_only = symmetry_transformations(_info((), [cont]))
    moved = np.einsum("sij,j->si", cont_only[0], p_on_axis) + cont_only[1]
    assert np.abs(moved - p_on_axis).max() < 1e-9
