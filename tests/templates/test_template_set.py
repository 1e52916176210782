import json

import numpy as np
import pytest

from opformer_mf.geometry import icosphere
from opformer_mf.nocs import ObjectFrame
from opformer_mf.templates.template_set import TemplateSet, TemplateSetError
from opformer_mf.templates.views import template_cameras


def _fake_set(n_level=0, size=32, seed=0) -> TemplateSet:
    """A synthetic set: a sphere of radius 50 mm seen from the template cameras (analytic depth and NOCS)."""
    rng = np.random.default_rng(seed)
    frame = ObjectFrame(center=np.array([1.0, 2.0, 3.0]), radius=50.0)
    K, poses, vertex = template_cameras(frame, n_level, size)
    n = len(poses)
    v, u = np.mgrid[:size, :size]
    rays = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(K).T  # z = 1
    depth = np.zeros((n, size, size), np.float32)
    nocs = np.zeros((n, size, size, 3), np.float32)
    for i, T in enumerate(poses):
        c = T[:3, :3] @ frame.center + T[:3, 3]  # sphere centre in camera
        # |s r - c|^2 = R^2 with r = rays (z = 1)
        a = (rays**2).sum(1)
        b = -2 * rays @ c
        cc = c @ c - (0.8 * frame.radius) ** 2
        disc = b * b - 4 * a * cc
        s = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0)
        depth[i] = s.reshape(size, size)
        pts_cam = rays * s[:, None]
        pts_obj = (pts_cam - T[:3, 3]) @ T[:3, :3]
        nocs[i] = np.where(depth[i][..., None] > 0, frame.to_nocs(pts_obj).reshape(size, size, 3), 0)
    mask = depth > 0
    rgb = rng.integers(0, 256, size=(n, size, size, 3), dtype=np.uint8)
    return TemplateSet(obj_id=7, rgb=rgb, depth=depth, mask=mask, nocs=nocs.astype(np.float32),
                       K=np.repeat(K[None], n, 0), poses=poses, frame=frame, level=n_level, view_vertex=vertex,
                       source={"type": "cad", "from": "test"})


def test_save_load_lossless(tmp_path):
    ts = _fake_set()
    ts.save(tmp_path / "t")
    back = TemplateSet.load(tmp_path / "t")
    meta = json.loads((tmp_path / "t" / "templates.json").read_text())
    assert len(back) == 12 and back.obj_id == 7 and back.level == 0
    np.testing.assert_array_equal(back.rgb, ts.rgb)
    np.testing.assert_array_equal(back.mask, ts.mask)
    assert np.abs(back.depth - ts.depth).max() <= meta["depth_scale"] / 2 + 1e-4
    assert np.abs(back.nocs - ts.nocs).max() <= 1 / 65535
    np.testing.assert_allclose(back.poses, ts.poses, atol=1e-12)
    np.testing.assert_allclose(back.K, ts.K)
    assert back.neighbours == [list(n) for n in icosphere(0).neighbours]
    assert back.source == {"type": "cad", "from": "test"}
    # NOCS decodes to points consistent with depth: lift view 0 and compare.
    pts = back.object_points(0)[back.mask[0]]
    assert np.abs(np.linalg.norm(pts - back.frame.center, axis=1) - 40.0).max() < 0.05


def test_parallel_save_writes_the_same_bytes_with_the_umask(tmp_path):
    """The threaded writer's files do not depend on the thread count, each PNG holds exactly OpenCV's encoding of
    the view's array (the serial writer's bytes), and files and folders get the process umask's modes."""
    import os

    import cv2

    ts = _fake_set(n_level=1, size=24)
    old = os.umask(0o027)
    try:
        ts.save(tmp_path / "one", workers=1)
        ts.save(tmp_path / "many", workers=5)
    finally:
        os.umask(old)
    files = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one").rglob("*") if p.is_file())
    assert len(files) == 4 * len(ts) + 4
    for rel in files:
        assert (tmp_path / "one" / rel).read_bytes() == (tmp_path / "many" / rel).read_bytes(), rel
    depth_scale = json.loads((tmp_path / "one" / "templates.json").read_text())["depth_scale"]
    i = 41
    nocs16 = (np.round(ts.nocs[i] * 65535.0).astype(np.uint16) * ts.mask[i][..., None]).astype(np.uint16)
    expect = {
        f"rgb/{i:06d}.png": ts.rgb[i][..., ::-1],
        f"depth/{i:06d}.png": np.round(ts.depth[i] / depth_scale).astype(np.uint16),
        f"mask_visib/{i:06d}_000000.png": ts.mask[i].astype(np.uint8) * 255,
        f"nocs/{i:06d}.png": nocs16[..., ::-1],
    }
    for rel, arr in expect.items():
        assert (tmp_path / "many" / rel).read_bytes() == cv2.imencode(".png", np.ascontiguousarray(arr))[1].tobytes()
    assert (tmp_path / "many").stat().st_mode & 0o777 == 0o750
    assert (tmp_path / "many" / "rgb").stat().st_mode & 0o777 == 0o750
    assert (tmp_path / "many" / "rgb" / "000000.png").stat().st_mode & 0o777 == 0o640
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left behind


def test_bop_files_are_valid(tmp_path):
    _fake_set().save(tmp_path / "t")
    gt = json.loads((tmp_path / "t" / "scene_gt.json").read_text())
    cam = json.loads((tmp_path / "t" / "scene_camera.json").read_text())
    assert set(gt) == set(cam) == {str(i) for i in range(12)}
    assert len(gt["0"][0]["cam_R_m2c"]) == 9 and gt["0"][0]["obj_id"] == 7
    assert (tmp_path / "t" / "mask_visib" / "000011_000000.png").exists()


def test_existing_output_refused(tmp_path):
    ts = _fake_set()
    ts.save(tmp_path / "t")
    with pytest.raises(FileExistsError, match="overwrite"):
        ts.save(tmp_path / "t")
    ts.save(tmp_path / "t", overwrite=True)


@pytest.mark.parametrize("damage,match", [
    (lambda d: (d / "nocs" / "000003.png").unlink(), "000003.png"),
    (lambda d: (d / "rgb" / "000002.png").write_bytes(b"garbage"), "000002.png"),
    (lambda d: (d / "templates.json").unlink(), "templates.json"),
    (lambda d: _edit_json(d / "templates.json", num_views=13), "scene_camera.json"),
    (lambda d: _edit_json(d / "templates.json", format_version=99), "version"),
])
def test_damaged_set_names_the_file(tmp_path, damage, match):
    _fake_set().save(tmp_path / "t")
    damage(tmp_path / "t")
    with pytest.raises(TemplateSetError, match=match):
        TemplateSet.load(tmp_path / "t")


def _edit_json(path, **kw):
    d = json.loads(path.read_text())
    d.update(kw)
    path.write_text(json.dumps(d))


def test_validate_rejects_inconsistent_arrays():
    ts = _fake_set()
    ts.mask = ts.mask.copy()
    ts.mask[0, 0, 0] = ~ts.mask[0, 0, 0]
    with pytest.raises(TemplateSetError, match="mask"):
        ts.validate()


def test_resized_matches_rendering_at_that_size():
    """Templates made at 112 px and resampled to 56 px agree with templates rendered at 56 px (the estimator feeds a
    network trained at 224 px with 420 px templates this way)."""
    from opformer_mf.geometry import backproject
    from opformer_mf.templates.cad import templates_from_mesh
    from opformer_mf.synthetic.procedural import make_textured_object

    mesh = make_textured_object(seed=3)
    big = templates_from_mesh(mesh, obj_id=1, level=0, size=112, progress=False)
    ref = templates_from_mesh(mesh, obj_id=1, level=0, size=56, progress=False)
    small = big.resized(56)
    assert small.size == (56, 56) and big.resized(112) is big
    np.testing.assert_allclose(small.K, ref.K, atol=1e-9)
    np.testing.assert_allclose(small.poses, ref.poses)
    inter = (small.mask & ref.mask).sum()
    assert inter / (small.mask | ref.mask).sum() > 0.9
    both = small.mask & ref.mask
    assert np.median(np.abs(small.depth[both] - ref.depth[both])) < 0.01 * np.median(ref.depth[both])
    assert np.abs(small.rgb.astype(float) - ref.rgb.astype(float))[both].mean() < 25
    assert not small.depth[~small.mask].any() and not small.nocs[~small.mask].any()
    # depth and NOCS stay one surface point: the back-projected depth lands on the NOCS-decoded point (within the half
    # source pixel that nearest sampling may shift it)
    v, u = np.nonzero(small.mask[0])
    cam = backproject(np.stack([u, v], -1).astype(float), small.depth[0][v, u], small.K[0])
    R, t = small.poses[0][:3, :3], small.poses[0][:3, 3]
    obj = (cam - t) @ R
    err = np.linalg.norm(obj - small.object_points(0)[v, u], axis=-1)
    px_mm = small.depth[0][v, u] / small.K[0][0, 0]  # one 56 px pixel at that depth
    assert np.median(err / px_mm) < 0.6
    with pytest.raises(ValueError, match="positive"):
        big.resized(0)
