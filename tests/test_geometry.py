import numpy as np
import pytest

from opformer_mf.geometry import (
    check_pose, crop_camera, icosphere, invert_pose, look_at, make_K, pose_from_crop, pose_to_crop, project,
    transform_points, viewpoint_poses, backproject, warp_to_crop,
)


@pytest.mark.parametrize("level,count", [(0, 12), (1, 42), (2, 162), (3, 642)])
def test_icosphere_counts_and_neighbours(level, count):
    ico = icosphere(level)
    assert len(ico) == count
    np.testing.assert_allclose(np.linalg.norm(ico.vertices, axis=1), 1.0, atol=1e-12)
    degrees = np.array([len(n) for n in ico.neighbours])
    assert (degrees[:12] == 5).all() and (degrees[12:] == 6).all()
    for i, nb in enumerate(ico.neighbours):
        for j in nb:
            assert i in ico.neighbours[j]
    # Neighbours are the closest vertices: the one-ring is at the minimal edge distance scale.
    d = np.linalg.norm(ico.vertices[:, None] - ico.vertices[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    assert np.all(d.min(1) <= np.array([d[i, list(nb)].min() for i, nb in enumerate(ico.neighbours)]) + 1e-12)
    # Finer levels contain the coarser ones as their first vertices.
    if level > 0:
        np.testing.assert_allclose(ico.vertices[: len(icosphere(level - 1))], icosphere(level - 1).vertices)


def test_look_at_points_camera_at_target():
    rng = np.random.default_rng(0)
    for _ in range(20):
        eye = rng.normal(size=3) * 500
        target = rng.normal(size=3) * 10
        T = look_at(eye, target)
        check_pose(T)
        p = transform_points(T, target[None])[0]
        assert p[0] == pytest.approx(0, abs=1e-9) and p[1] == pytest.approx(0, abs=1e-9) and p[2] > 0
        np.testing.assert_allclose(transform_points(T, eye[None])[0], 0, atol=1e-9)
        # World +z projects upward in the image (smaller v) unless looking along it.
        up_cam = T[:3, :3] @ np.array([0, 0, 1.0])
        assert up_cam[1] <= 1e-9


def test_viewpoint_poses_look_at_origin():
    T = viewpoint_poses(1, 600.0)
    assert T.shape == (42, 4, 4)
    np.testing.assert_allclose(T[:, :3, 3], np.tile([0, 0, 600.0], (42, 1)), atol=1e-9)
    for Ti in T:
        check_pose(Ti)


def test_crop_round_trip_is_exact():
    rng = np.random.default_rng(1)
    K = make_K(600.0, 610.0, 319.5, 239.5)
    for _ in range(10):
        box = np.array([rng.uniform(0, 500), rng.uniform(0, 350), rng.uniform(20, 200), rng.uniform(20, 200)])
        crop = crop_camera(K, box, size=420)
        pts = rng.normal(size=(100, 3)) * 50 + [0, 0, 800]
        uv = project(pts, K)
        # Through the crop camera: rotate points into the crop frame, project with the crop K.
        uv_crop = project(pts @ crop.R_crop_from_cam.T, crop.K)
        np.testing.assert_allclose(crop.orig_to_crop(uv), uv_crop, atol=1e-6)
        np.testing.assert_allclose(crop.crop_to_orig(uv_crop), uv, atol=1e-6)
        T = np.eye(4)
        T[:3, 3] = [10, -20, 700]
        np.testing.assert_allclose(pose_from_crop(pose_to_crop(T, crop), crop), T, atol=1e-12)


def test_crop_centres_box_and_fills_size():
    K = make_K(500.0, 500.0, 320.0, 240.0)
    box = np.array([400.0, 100.0, 80.0, 60.0])
    crop = crop_camera(K, box, size=420, pad=1.0)
    centre = crop.orig_to_crop(np.array([[box[0] + box[2] / 2 - 0.5, box[1] + box[3] / 2 - 0.5]]))[0]
    np.testing.assert_allclose(centre, [209.5, 209.5], atol=1e-9)
    corners = np.array([[box[0] - 0.5, box[1] - 0.5], [box[0] + box[2] - 0.5, box[1] + box[3] - 0.5]])
    c = crop.orig_to_crop(corners) - 209.5
    # The longer side just fits (within the tilt of the virtual camera).
    assert 190 < np.abs(c).max() <= 210.0 + 1e-9


def test_warp_to_crop_samples_the_right_pixels():
    K = make_K(500.0, 500.0, 320.0, 240.0)
    img = np.zeros((480, 640), np.float32)
    yy, xx = np.mgrid[:480, :640]
    img[:] = xx + 1000 * yy  # each pixel encodes its own coordinates
    crop = crop_camera(K, np.array([200, 150, 100, 100]), size=64)
    out = warp_to_crop(img, crop)
    uv = crop.crop_to_orig(np.array([[10.0, 20.0], [40.0, 5.0]]))
    for (u, v), (cu, cv_) in zip(uv, [(10, 20), (40, 5)]):
        assert out[cv_, cu] == pytest.approx(u + 1000 * v, abs=2.0)


def test_backproject_inverts_project():
    K = make_K(600, 600, 320, 240)
    pts = np.random.default_rng(2).normal(size=(50, 3)) * 30 + [0, 0, 500]
    np.testing.assert_allclose(backproject(project(pts, K), pts[:, 2], K), pts, atol=1e-9)


def test_invert_pose_and_check_pose_errors():
    T = look_at([100, 200, 300], [0, 0, 0])
    np.testing.assert_allclose(invert_pose(T) @ T, np.eye(4), atol=1e-12)
    bad = T.copy()
    bad[0, 0] += 0.1
    with pytest.raises(ValueError, match="orthonormal"):
        check_pose(bad)
    bad = T.copy()
    bad[1, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        check_pose(bad)


def test_perturb_poses_turns_and_moves_each_camera_by_the_stated_amounts():
    from opformer_mf.geometry import perturb_poses, rotation_angle_deg

    rng = np.random.default_rng(0)
    T = np.stack([look_at(rng.normal(size=3) * 300, np.zeros(3)) for _ in range(5)])
    P = perturb_poses(T, 0.3, 2.0, np.random.default_rng(1))
    assert P.shape == T.shape and not np.shares_memory(P, T)
    for a, b in zip(T, P):
        check_pose(b)
        assert abs(rotation_angle_deg(a[:3, :3], b[:3, :3]) - 0.3) < 1e-9
        dR = b[:3, :3] @ a[:3, :3].T
        assert abs(np.linalg.norm(b[:3, 3] - dR @ a[:3, 3]) - 2.0) < 1e-9
    np.testing.assert_array_equal(P, perturb_poses(T, 0.3, 2.0, np.random.default_rng(1)))


def test_camera_centers_are_where_the_inverse_pose_puts_the_camera():
    from opformer_mf.geometry import camera_centers, invert_pose, random_rotation

    rng = np.random.default_rng(0)
    T = np.tile(np.eye(4), (5, 1, 1))
    for P in T:
        P[:3, :3], P[:3, 3] = random_rotation(rng), rng.normal(size=3) * 100.0
    np.testing.assert_allclose(camera_centers(T), [invert_pose(P)[:3, 3] for P in T], atol=1e-9)


def test_fibonacci_sphere_is_unit_and_balanced():
    from opformer_mf.geometry import fibonacci_sphere

    d = fibonacci_sphere(200)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert np.abs(d.mean(0)).max() < 0.02 and len(np.unique(d.round(6), axis=0)) == 200
