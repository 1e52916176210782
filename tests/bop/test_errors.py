import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import bop_toolkit_oracle as oracle
from opformer_mf.bop.analytic import PlaneRenderer, SphereRenderer, composite_depth, icosphere_vertices
from opformer_mf.bop.dataset import ContinuousSymmetry, ModelInfo
from opformer_mf.bop.errors import (
    VSD_TAUS,
    depth_to_dist,
    mspd,
    mspd_batch,
    mssd,
    mssd_batch,
    overlapping_sphere_projections,
    prepare_model,
    vsd,
)
from opformer_mf.bop.writers import points_diameter

K = np.array([[500.0, 0.0, 99.5], [0.0, 500.0, 74.5], [0.0, 0.0, 1.0]])


def _cylinder_points(n_ring=24, n_z=5, r=30.0, h=80.0):
    a = np.linspace(0, 2 * np.pi, n_ring, endpoint=False)
    z = np.linspace(-h / 2, h / 2, n_z)
    ring = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    pts = np.concatenate([np.c_[ring, np.full(n_ring, zz)] for zz in z] + [np.array([[0, 0, -h / 2], [0, 0, h / 2]])])
    return pts


def _model(pts, disc=(), cont=()):
    info = ModelInfo(1, points_diameter(pts), pts.min(0), np.ptp(pts, 0),
                     np.asarray(list(disc), float).reshape(-1, 4, 4), list(cont))
    return info, prepare_model(1, pts, info)


def _pose(rng, z=700.0):
    return Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix(), np.array([rng.uniform(-50, 50),
                                                                                             rng.uniform(-50, 50), z])


def test_identity_estimate_has_zero_errors(rng):
    pts = _cylinder_points()
    _, m = _model(pts, cont=[ContinuousSymmetry(np.array([0, 0, 1.0]), np.zeros(3))])
    R, t = _pose(rng)
    assert mssd(R, t, R, t, m) == 0.0
    assert mspd(R, t, R, t, K, m) == 0.0
    ren = SphereRenderer({1: 40.0})
    depth = ren(1, K, R, t, 200, 150)
    assert np.all(vsd(R, t, R, t, depth, K, 15.0, VSD_TAUS, 80.0, ren, 1) == 0.0)


@pytest.mark.parametrize("k", [0.5, 3.0, 17.25])
def test_translation_offset_gives_mssd_k(rng, k):
    pts = _cylinder_points()
    _, m = _model(pts)  # no symmetry
    R, t = _pose(rng)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    assert abs(mssd(R, t + k * d, R, t, m) - k) < 1e-9


def test_mssd_is_inf_when_spheres_do_not_overlap(rng):
    pts = _cylinder_points()
    info, m = _model(pts)
    R, t = _pose(rng)
    far = t + np.array([info.diameter, 0.0, 0.0])
    assert mssd(R, far, R, t, m) == np.inf
    assert np.isfinite(mssd(R, t + np.array([info.diameter * 0.999, 0, 0]), R, t, m))


def test_rotation_about_continuous_axis_is_below_discretisation_residual(rng):
    pts = _cylinder_points()
    axis = np.array([0.0, 0.0, 1.0])
    info, m = _model(pts, cont=[ContinuousSymmetry(axis, np.zeros(3))])
    _, m_plain = _model(pts)
    R, t = _pose(rng)
    step = 2 * np.pi / 315
    angle = 17.5 * step  # halfway between two discretised rotations: the worst case
    Re = R @ Rotation.from_rotvec(angle * axis).as_matrix()
    rho = np.linalg.norm(pts[:, :2], axis=1).max()  # farthest vertex from the axis
    residual = 2 * rho * np.sin(step / 4)  # chord of half a step
    e = mssd(Re, t, R, t, m)
    assert 0 < e <= residual + 1e-9
    assert mssd(Re, t, R, t, m_plain) > 10 * residual  # without the symmetry the error is large


def test_mspd_scales_with_focal_and_matches_projection(rng):
    pts = _cylinder_points()
    _, m = _model(pts)
    R = np.eye(3)
    t = np.array([0.0, 0.0, 800.0])
    dx = 4.0  # lateral shift in mm -> fx * dx / z pixels for every vertex at depth z; max over the nearest vertices
    e = mspd(R, t + np.array([dx, 0, 0]), R, t, K, m)
    z_min = 800.0 + pts[:, 2].min()
    assert abs(e - K[0, 0] * dx / z_min) < 1e-9
    K2 = K.copy()
    K2[0, 0] *= 2
    assert abs(mspd(R, t + np.array([dx, 0, 0]), R, t, K2, m) - 2 * e) < 1e-9


def test_batched_errors_equal_the_loop_reference(rng):
    pts, _ = icosphere_vertices(1.0, 2)
    pts = pts * np.array([40.0, 25.0, 60.0])  # ellipsoid, 162 vertices
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    info, m = _model(pts, disc=[flip], cont=[ContinuousSymmetry(np.array([0.0, 0.0, 1.0]), np.zeros(3))])
    syms = oracle.symmetries(info.to_json())
    n = 12
    Rg = Rotation.random(n, random_state=3).as_matrix()
    tg = np.c_[rng.uniform(-60, 60, (n, 2)), rng.uniform(500, 900, n)]
    Re = Rotation.from_rotvec(rng.normal(0, 0.3, (n, 3))).as_matrix() @ Rg
    te = tg + rng.normal(0, 15, (n, 3))
    te[0] = tg[0] + [info.diameter + 1, 0, 0]  # no overlap -> inf
    a = mssd_batch(Re, te, Rg, tg, m)
    b = mspd_batch(Re, te, Rg, tg, K, m)
    for i in range(n):
        ref_a = oracle.mssd(Re[i], te[i], Rg[i], tg[i], pts, syms)
        if i == 0:
            assert a[i] == np.inf
        else:
            assert abs(a[i] - ref_a) < 1e-9 * max(1.0, ref_a)
        ref_b = oracle.mspd(Re[i], te[i], Rg[i], tg[i], K, pts, syms)
        assert abs(b[i] - ref_b) < 1e-9 * max(1.0, ref_b)


def test_depth_to_dist_offsets_for_crops(rng):
    depth = rng.uniform(500, 900, (15, 20)).astype(np.float32)
    full = depth_to_dist(depth, K)
    assert np.array_equal(depth_to_dist(depth[3:9, 5:17], K, 5, 3), full[3:9, 5:17])
    assert np.allclose(full, oracle.dist_im(depth, K), rtol=0, atol=1e-9)


def test_vsd_plane_depth_offset_per_tau():
    ren = PlaneRenderer({1: None})  # infinite fronto-parallel plane: every pixel is covered in both poses
    R = np.eye(3)
    t_gt = np.array([0.0, 0.0, 1000.0])
    depth_test = ren(1, K, R, t_gt, 200, 150)
    diameter = 100.0
    e = vsd(R, t_gt + np.array([0, 0, 12.0]), R, t_gt, depth_test, K, 15.0, VSD_TAUS, diameter, ren, 1)
    # |dist_gt - dist_est| / diameter is 0.12 (x a ray factor <= 1.0001): costly for tau 0.05, 0.10 only.
    assert np.array_equal(e, np.array([1.0, 1.0] + [0.0] * 8))


def test_vsd_union_empty_is_one():
    ren = SphereRenderer({1: 10.0})
    R = np.eye(3)
    behind = np.array([0.0, 0.0, -500.0])  # not rendered
    depth_test = np.zeros((150, 200), np.float32)
    assert np.array_equal(vsd(R, behind, R, behind, depth_test, K, 15.0, VSD_TAUS, 20.0, ren, 1), np.ones(10))


def test_vsd_occluded_gt_identity_is_zero_and_crop_matches_full_image(rng):
    ren = SphereRenderer({1: 40.0, 2: 30.0})
    R = np.eye(3)
    t1 = np.array([10.0, 5.0, 800.0])
    occluder = ren(2, K, R, np.array([30.0, 5.0, 650.0]), 200, 150)
    depth_test = composite_depth([ren(1, K, R, t1, 200, 150), occluder])
    assert np.all(vsd(R, t1, R, t1, depth_test, K, 15.0, VSD_TAUS, 80.0, ren, 1) == 0.0)
    for _ in range(5):
        te = t1 + rng.normal(0, 12, 3)
        ours = vsd(R, te, R, t1, depth_test, K, 15.0, VSD_TAUS, 80.0, ren, 1)
        ref = oracle.vsd(R, te, R, t1, depth_test, K, 15.0, list(VSD_TAUS), 80.0, ren, 1)
        assert np.array_equal(ours, np.array(ref))


def test_sphere_projection_overlap():
    assert overlapping_sphere_projections(50.0, np.array([0, 0, 1000.0]), np.array([60.0, 0, 1000.0]))
    assert not overlapping_sphere_projections(50.0, np.array([0, 0, 1000.0]), np.array([120.0, 0, 1000.0]))
    assert not overlapping_sphere_projections(50.0, np.array([0, 0, 0.0]), np.array([0.0, 0, 1000.0]))


@pytest.mark.parametrize("case", ["offset_axis", "two_axes", "near_camera", "many_discrete"])
def test_branch_and_bound_is_exact_on_hard_cases(rng, case):
    """Random non-convex clouds, symmetry axes off the origin, two continuous axes, objects close to the camera."""
    pts = rng.normal(size=(300, 3)) * np.array([30.0, 20.0, 45.0])
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    flip[:3, 3] = [0.0, 4.0, -3.0]
    cont = [ContinuousSymmetry(np.array([0.2, 0.1, 1.0]), np.array([5.0, -3.0, 2.0]))]
    disc = [flip]
    if case == "two_axes":
        cont.append(ContinuousSymmetry(np.array([1.0, 0.0, 0.0]), np.zeros(3)))
    if case == "many_discrete":  # 6 symmetries and no continuous one: the bounded path without angles
        cont = []
        disc = []
        for k in range(1, 6):
            T = np.eye(4)
            T[:3, :3] = Rotation.from_rotvec([0, 0, k * np.pi / 3]).as_matrix()
            disc.append(T)
    info, m = _model(pts, disc=disc, cont=cont)
    syms = oracle.symmetries(info.to_json())
    assert len(m.sym_R) == len(syms)
    n = 8
    z = 180.0 if case == "near_camera" else 700.0
    Rg = Rotation.random(n, random_state=int(rng.integers(1000))).as_matrix()
    tg = np.c_[rng.uniform(-40, 40, (n, 2)), np.full(n, z) + rng.uniform(0, 30, n)]
    Re = Rotation.from_rotvec(rng.normal(0, 0.5, (n, 3))).as_matrix() @ Rg
    te = tg + rng.normal(0, 6, (n, 3))
    a = mssd_batch(Re, te, Rg, tg, m)
    b = mspd_batch(Re, te, Rg, tg, K, m)
    ref_a = np.array([oracle.mssd(Re[i], te[i], Rg[i], tg[i], pts, syms) for i in range(n)])
    ref_b = np.array([oracle.mspd(Re[i], te[i], Rg[i], tg[i], K, pts, syms) for i in range(n)])
    assert np.allclose(a, ref_a, rtol=1e-9, atol=1e-9)
    assert np.allclose(b, ref_b, rtol=1e-9, atol=1e-9)
    # With a cap, values below it stay exact and values above it only need to be >= the true value (>= cap).
    cap_a, cap_b = np.median(ref_a), np.median(ref_b)
    ca, cb = mssd_batch(Re, te, Rg, tg, m, cap=cap_a), mspd_batch(Re, te, Rg, tg, K, m, cap=cap_b)
    lo_a, lo_b = ref_a < cap_a, ref_b < cap_b
    assert np.allclose(ca[lo_a], ref_a[lo_a], rtol=1e-9) and np.all(ca[~lo_a] >= ref_a[~lo_a] - 1e-9)
    assert np.allclose(cb[lo_b], ref_b[lo_b], rtol=1e-9) and np.all(cb[~lo_b] >= ref_b[~lo_b] - 1e-9)
