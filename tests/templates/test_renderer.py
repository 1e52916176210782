"""CAD renderer: exact depth / xyz, OpenCV pixel convention, textures, colours, lighting, scenes, batching."""

import numpy as np
import pytest
import trimesh

from opformer_mf.templates.mesh import Mesh
from opformer_mf.synthetic.procedural import checker_colour_at_uv, make_checker_mesh, make_textured_object
from opformer_mf.templates.renderer import (
    Light, Renderer, RendererError, crease_normals, is_closed_outward, projection_from_K,
)

S = 420


@pytest.fixture(scope="module")
def renderer():
    with Renderer(S, S) as r:
        yield r


def make_K(f=500.0, cx=(S - 1) / 2, cy=(S - 1) / 2, fy=None):
    return np.array([[f, 0.0, cx], [0.0, f if fy is None else fy, cy], [0.0, 0.0, 1.0]])


def rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.deg2rad(deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def pose(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def pixel_rays(K, W=S, H=S):
    """[H,W,3] rays with z = 1 through OpenCV pixel centres."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    return np.stack([u, v, np.ones_like(u)], -1).astype(np.float64) @ np.linalg.inv(K).T


def backproject(depth, K):
    return pixel_rays(K, depth.shape[1], depth.shape[0]) * depth[..., None]


def interior(mask, px=1):
    """mask eroded by px pixels (4-neighbourhood): excludes silhouette pixels where tessellation dominates."""
    m = mask.copy()
    for _ in range(px):
        m[1:] &= m[:-1].copy()
        m[:-1] &= m[1:].copy()
        m[:, 1:] &= m[:, :-1].copy()
        m[:, :-1] &= m[:, 1:].copy()
    return m


def box_mesh(half):
    tm = trimesh.creation.box(extents=2 * np.asarray(half, float))
    return Mesh(tm.vertices, tm.faces)


# --------------------------------------------------------------------------------------------------------------------
# geometry


def test_projection_matrix_maps_pixel_centres():
    K = make_K(612.3, 301.7, 188.2, fy=598.1)
    W, H = 640, 400
    P = projection_from_K(K, W, H, 100.0, 2000.0)
    X = np.array([[10.0, -20.0, 500.0], [-150.0, 60.0, 1500.0]])
    clip = np.c_[X, np.ones(2)] @ P.T
    ndc = clip[:, :3] / clip[:, 3:]
    win = (ndc[:, :2] + 1) / 2 * [W, H]  # window coords of the point
    uv = (X @ K.T)[:, :2] / X[:, 2:]
    np.testing.assert_allclose(win, uv + 0.5, atol=1e-9)  # GL samples pixel (u, v) at window (u + .5, v + .5)
    np.testing.assert_allclose(ndc[:, 2], [2 * (1 / 100 - 1 / 500) / (1 / 100 - 1 / 2000) - 1,
                                           2 * (1 / 100 - 1 / 1500) / (1 / 100 - 1 / 2000) - 1], atol=1e-9)


@pytest.mark.parametrize("dist", [300.0, 650.0, 1000.0])
def test_sphere_depth_matches_ray_intersection(renderer, dist):
    radius = 60.0
    tm = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    mesh = Mesh(tm.vertices, tm.faces)
    K = make_K(f=dist * 1.2)
    c = np.array([15.0, -10.0, dist])
    out = renderer.render(mesh, K, pose(rot([1, 2, 3], 40), c)[None])
    d = out.depth[0]
    rays = pixel_rays(K)
    a, b, cc = (rays**2).sum(-1), -2 * rays @ c, c @ c - radius**2
    disc = b * b - 4 * a * cc
    hit = disc > 0
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    both = interior(hit) & interior(d > 0)
    assert both.sum() > 5000
    # Icosphere level 5 deviates from the sphere by < 0.02 mm; the renderer must add nothing visible on top.
    err = np.abs(d[both] - t[both])
    assert err.max() < 0.5 and np.median(err) < 0.05
    # Silhouettes agree up to tessellation: only boundary pixels may differ.
    assert (hit ^ (d > 0)).sum() < 0.01 * hit.sum()


@pytest.mark.parametrize("dist", [300.0, 1000.0])
def test_box_depth_matches_ray_intersection_and_silhouette(renderer, dist):
    half = np.array([40.0, 25.0, 15.0])
    mesh = box_mesh(half)
    K = make_K(f=dist * 1.1, cx=200.3, cy=215.8)
    T = pose(rot([0.3, -1, 0.5], 35), [-12.0, 8.0, dist])
    d = renderer.render(mesh, K, T[None]).depth[0]
    # Slab test in the object frame: ray x(s) = o + s * r with o = R^T (-t), r = R^T ray.
    R, t = T[:3, :3], T[:3, 3]
    rays = pixel_rays(K).reshape(-1, 3)
    o = R.T @ -t
    r = rays @ R
    with np.errstate(divide="ignore", invalid="ignore"):
        s1, s2 = (-half - o) / r, (half - o) / r
    s_near = np.minimum(s1, s2).max(1)
    s_far = np.maximum(s1, s2).min(1)
    hit = (s_near < s_far) & (s_far > 0)
    z = np.where(hit, s_near, 0).reshape(S, S)  # ray z component is 1, so s = camera z
    hit = hit.reshape(S, S)
    m = d > 0
    both = hit & m
    assert np.abs(d[both] - z[both]).max() < 0.5
    assert np.median(np.abs(d[both] - z[both])) < 0.01
    # A planar mesh is exact: the silhouette must match pixel-for-pixel (a half-pixel shift would flip whole edge
    # rows/columns, i.e. ~ perimeter pixels).
    assert (hit ^ m).sum() <= 0.002 * hit.sum()


def test_backprojected_depth_lies_on_mesh_and_xyz_agrees(renderer):
    mesh = make_textured_object(3, "blob", faces_target=6000)
    K = make_K(f=900.0)
    T = pose(rot([1, -1, 0.2], 70), [5.0, -3.0, 450.0])
    out = renderer.render(mesh, K, T[None])
    m = out.mask[0]
    assert m.sum() > 10000
    pts_cam = backproject(out.depth[0], K)[m]
    pts_obj = (pts_cam - T[:3, 3]) @ T[:3, :3]
    rng = np.random.default_rng(0)
    sel = rng.choice(len(pts_obj), 3000, replace=False)
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    _, dist, _ = trimesh.proximity.closest_point(tm, pts_obj[sel])
    assert np.median(dist) < 0.2 and np.percentile(dist, 99) < 0.5
    # xyz is the object point of the same surface sample: agrees with the back-projection to float32 precision.
    np.testing.assert_allclose(out.xyz[0][m], pts_obj, atol=0.05)
    # mask is depth > 0; nothing is written outside it.
    np.testing.assert_array_equal(out.mask, out.depth > 0)
    assert not out.xyz[0][~m].any() and not out.rgb[0][~m].any()


@pytest.mark.parametrize("size,cx,cy", [((420, 420), 210.0, 210.0), ((321, 243), 100.0, 177.0)])
def test_half_pixel_convention_tiny_square(size, cx, cy):
    """A 3 x 3 px square centred on the principal ray covers exactly pixels cx-1..cx+1, cy-1..cy+1."""
    W, H = size
    f, z = 500.0, 500.0  # 1 mm = 1 px at this depth
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    plane = make_checker_mesh(size_mm=3.0)  # [-1.5, 1.5]^2 mm: its edges sit half-way between pixel centres
    with Renderer(W, H) as r:
        out = r.render(plane, K, pose(np.eye(3), [0, 0, z])[None])
    expect = np.zeros((H, W), bool)
    expect[int(cy) - 1 : int(cy) + 2, int(cx) - 1 : int(cx) + 2] = True
    np.testing.assert_array_equal(out.mask[0], expect)
    # render -> back-project -> project lands on the same pixel.
    vv, uu = np.nonzero(out.mask[0])
    X = backproject(out.depth[0], K)[vv, uu]
    uv = (X @ K.T)[:, :2] / X[:, 2:]
    np.testing.assert_allclose(uv, np.stack([uu, vv], 1), atol=1e-3)
    np.testing.assert_allclose(out.depth[0][vv, uu], z, atol=1e-3)


def test_silhouette_centroid_is_projected_centre(renderer):
    """Sub-pixel check: the mask centroid of a fronto-parallel square equals the projection of its centre."""
    plane = make_checker_mesh(size_mm=40.0)
    K = make_K(f=700.0, cx=190.25, cy=231.6)
    for t in ([0.0, 0.0, 500.0], [37.3, -21.9, 640.0]):
        m = renderer.render(plane, K, pose(np.eye(3), t)[None]).mask[0]
        vv, uu = np.nonzero(m)
        proj = K @ np.asarray(t)
        proj = proj[:2] / proj[2]
        np.testing.assert_allclose([uu.mean(), vv.mean()], proj, atol=0.3)
        # Area = side^2 in pixels (a half-pixel shift with rounding would not move this, the centroid test does).
        side = 40.0 * 700.0 / t[2]
        assert abs(m.sum() - side**2) < 2 * 2 * side + 4


# --------------------------------------------------------------------------------------------------------------------
# appearance


def test_checker_texture_colours_appear_where_uvs_say(renderer):
    n = 8
    plane = make_checker_mesh(size_mm=100.0, n_checks=n)
    K = make_K(f=800.0)
    for R in (np.eye(3), rot([0, 0, 1], 90) @ rot([1, 0, 0], 30)):
        T = pose(R, [3.0, -4.0, 500.0])
        out = renderer.render(plane, K, T[None], light=Light(ambient=1.0, diffuse=0.0))
        i, j = np.meshgrid(np.arange(n), np.arange(n))
        uv = np.stack([(i.ravel() + 0.5) / n, (j.ravel() + 0.5) / n], 1)
        obj = np.c_[(uv - 0.5) * 100.0, np.zeros(len(uv))]  # plane: x, y = (uv - 1/2) * size
        cam = obj @ R.T + T[:3, 3]
        px = np.rint((cam @ K.T)[:, :2] / cam[:, 2:]).astype(int)
        got = out.rgb[0][px[:, 1], px[:, 0]].astype(int)
        want = checker_colour_at_uv(uv, n).astype(int)
        assert np.abs(got - want).max() <= 3, (got[:4], want[:4])
        assert len(np.unique(want, axis=0)) == 5  # white + 4 quadrant colours: flips/rotations would show


def test_vertex_colours_are_interpolated(renderer):
    # A quad whose red channel ramps with x and whose blue is constant.
    v = np.array([[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]], np.float32)
    cols = np.array([[0.0, 0.5, 0.8], [1.0, 0.5, 0.8], [1.0, 0.5, 0.8], [0.0, 0.5, 0.8]], np.float32)
    quad = Mesh(v, np.array([[0, 1, 2], [0, 2, 3]]), vertex_colors=cols)
    out = renderer.render(quad, make_K(800.0), pose(np.eye(3), [0, 0, 500.0])[None],
                          light=Light(ambient=1.0, diffuse=0.0))
    m = out.mask[0]
    red_expect = (out.xyz[0][m][:, 0] + 50.0) / 100.0 * 255.0
    assert np.abs(out.rgb[0][m][:, 0] - red_expect).max() <= 1.5
    assert np.abs(out.rgb[0][m][:, 1].astype(int) - 128).max() <= 1
    assert np.abs(out.rgb[0][m][:, 2].astype(int) - 204).max() <= 1


@pytest.mark.parametrize("tilt", [0.0, 60.0])
def test_lambert_shading_and_two_sided_normals(renderer, tilt):
    grey = np.full((4, 3), 0.8, np.float32)
    v = np.array([[-40, -40, 0], [40, -40, 0], [40, 40, 0], [-40, 40, 0]], np.float32)
    light = Light(direction=[0, 0, -1], ambient=0.3, diffuse=0.7)
    want = 0.8 * (0.3 + 0.7 * np.cos(np.deg2rad(tilt))) * 255
    for faces in ([[0, 1, 2], [0, 2, 3]], [[0, 2, 1], [0, 3, 2]]):  # both windings shade the same
        quad = Mesh(v, np.array(faces), vertex_colors=grey)
        out = renderer.render(quad, make_K(600.0), pose(rot([1, 0, 0], tilt), [0, 0, 400.0])[None], light=light)
        got = out.rgb[0][interior(out.mask[0], 2)]
        assert np.abs(got.astype(float) - want).max() <= 1.5


def test_inverted_winding_renders_identically(renderer):
    mesh = make_textured_object(1, "cylinder", faces_target=3000)
    flipped = Mesh(mesh.vertices, mesh.faces[:, ::-1], None, mesh.uvs, mesh.texture)
    assert is_closed_outward(mesh.vertices, mesh.faces) and not is_closed_outward(flipped.vertices, flipped.faces)
    K, T = make_K(900.0), pose(rot([1, 1, 0], 50), [0, 0, 400.0])[None]
    a, b = renderer.render(mesh, K, T), renderer.render(flipped, K, T)
    np.testing.assert_allclose(a.depth, b.depth, atol=0.1)
    assert np.mean(np.abs(a.rgb.astype(int) - b.rgb.astype(int)) > 2) < 0.002


def test_backface_culling_does_not_change_closed_mesh():
    mesh = make_textured_object(4, "composite", faces_target=4000)
    K, T = make_K(900.0), np.stack([pose(rot([1, 0.3, 0], a), [0, 0, 400.0]) for a in (0, 120, 240)])
    with Renderer(S, S, cull_back_faces=None) as r1, Renderer(S, S, cull_back_faces=False) as r2:
        with r1.ctx:
            assert r1._gpu_mesh(mesh).cull
        a, b = r1.render(mesh, K, T), r2.render(mesh, K, T)
    np.testing.assert_array_equal(a.mask, b.mask)
    # Only z-fighting pixels where front and back faces meet at grazing silhouettes may differ.
    assert np.mean(np.abs(a.depth - b.depth) > 1e-3) < 1e-3


def test_crease_normals_split_sharp_edges_only():
    box = trimesh.creation.box(extents=[2, 2, 2])  # 8 shared corner vertices
    src, n, f = crease_normals(box.vertices, box.faces, 50.0)
    assert len(src) == 24  # each corner split into 3 flat-shaded copies
    fn = np.cross(*(box.vertices[box.faces[:, 1:]] - box.vertices[box.faces[:, :1]]).transpose(1, 0, 2))
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    np.testing.assert_allclose(n[f].mean(1), fn, atol=1e-6)
    sphere = trimesh.creation.icosphere(3)
    src, n, _ = crease_normals(sphere.vertices, sphere.faces, 50.0)
    assert len(src) == len(sphere.vertices)  # smooth: no splits
    np.testing.assert_allclose(np.abs((n * sphere.vertices[src]).sum(1)), 1.0, atol=2e-3)


# --------------------------------------------------------------------------------------------------------------------
# batching, outputs, scenes


def test_batched_chunks_equal_single_renders():
    mesh = make_textured_object(2, "box", faces_target=2000)
    Ks = np.stack([make_K(f=500.0 + 40 * i, cx=200 + i, cy=205 - i) for i in range(5)])
    T = np.stack([pose(rot([1, i, 0.5], 30 * i), [i * 3.0, -i * 2.0, 350.0 + 20 * i]) for i in range(5)])
    with Renderer(160, 120, chunk_bytes=160 * 120 * 28 * 2) as r:  # 2 views per chunk -> 3 chunks
        assert r._tiles_per_chunk(28) == 2
        batch = r.render(mesh, Ks, T)
        depth_only = r.render_depth(mesh, Ks, T)
        for i in range(5):
            one = r.render(mesh, Ks[i], T[i])
            np.testing.assert_array_equal(batch.rgb[i], one.rgb[0])
            np.testing.assert_array_equal(batch.depth[i], one.depth[0])
            np.testing.assert_array_equal(batch.xyz[i], one.xyz[0])
    np.testing.assert_allclose(depth_only, batch.depth, atol=1e-4)
    assert batch.rgb.shape == (5, 120, 160, 3) and batch.depth.dtype == np.float32
    assert batch.xyz.shape == (5, 120, 160, 3)


def test_background_and_nocs(renderer):
    mesh = make_textured_object(5, "torus", faces_target=3000)
    K, T = make_K(700.0), pose(rot([1, 0, 0], 60), [0, 0, 400.0])[None]
    bg = np.random.default_rng(1).integers(0, 255, (S, S, 3), dtype=np.uint8)
    plain = renderer.render(mesh, K, T)
    out = renderer.render(mesh, K, T, background=bg)
    m = out.mask[0]
    np.testing.assert_array_equal(out.rgb[0][~m], bg[~m])
    np.testing.assert_array_equal(out.rgb[0][m], plain.rgb[0][m])
    c, rad = mesh.bbox_center(), mesh.bounding_radius()
    nocs = out.nocs(c, rad)[0]
    assert nocs[m].min() >= -1e-4 and nocs[m].max() <= 1 + 1e-4 and not nocs[~m].any()
    np.testing.assert_allclose(nocs[m], (out.xyz[0][m] - c) / (2 * rad) + 0.5, atol=1e-6)


def test_render_scene_occlusion_and_instances(renderer):
    front = make_textured_object(6, "box", size_mm=60.0, faces_target=1000)
    back = make_textured_object(7, "blob", size_mm=150.0, faces_target=3000)
    K = make_K(600.0)
    T_front, T_back = pose(rot([0, 1, 0], 20), [20.0, 0, 400.0]), pose(rot([1, 0, 0], 45), [0, 10.0, 650.0])
    scene = renderer.render_scene([back, front], [T_back, T_front], K)
    a = renderer.render(front, K, T_front[None])
    b = renderer.render(back, K, T_back[None])
    # Visible object = the nearer one; instance ids index the input list.
    da, db = np.where(a.mask[0], a.depth[0], np.inf), np.where(b.mask[0], b.depth[0], np.inf)
    expect = np.where(np.isinf(np.minimum(da, db)), -1, np.where(da < db, 1, 0))
    assert (expect == 1).sum() > 2000 and ((expect == 0) & a.mask[0]).sum() == 0
    assert np.mean(scene.instance != expect) < 1e-3
    ok = scene.instance == expect
    nearest = np.minimum(da, db)
    np.testing.assert_allclose(scene.depth[ok], np.where(np.isinf(nearest), 0, nearest)[ok], atol=1e-3)
    sel = ok & (expect == 1)
    np.testing.assert_allclose(scene.xyz[sel], a.xyz[0][sel], atol=1e-3)
    sel = ok & (expect == 0)
    np.testing.assert_allclose(scene.xyz[sel], b.xyz[0][sel], atol=1e-3)
    np.testing.assert_array_equal(scene.mask, scene.depth > 0)
    nocs = scene.nocs([back.bbox_center(), front.bbox_center()], [back.bounding_radius(), front.bounding_radius()])
    assert not nocs[~scene.mask].any() and nocs[scene.mask].min() > -1e-4 and nocs[scene.mask].max() < 1 + 1e-4
    sel = ok & (expect == 1)
    np.testing.assert_allclose(nocs[sel], a.nocs(front.bbox_center(), front.bounding_radius())[0][sel], atol=1e-5)
    # Draw order does not matter.
    swapped = renderer.render_scene([front, back], [T_front, T_back], K)
    np.testing.assert_array_equal(np.where(swapped.instance >= 0, 1 - swapped.instance, -1), scene.instance)


def test_inputs_are_checked(renderer):
    mesh = make_checker_mesh()
    with pytest.raises(ValueError, match="poses"):
        renderer.render(mesh, make_K(), np.eye(3))
    with pytest.raises(ValueError, match="K must be"):
        renderer.render(mesh, np.eye(4), np.eye(4))
    with pytest.raises(ValueError, match="background"):
        renderer.render(mesh, make_K(), pose(np.eye(3), [0, 0, 300.0]), background=np.zeros((5, 5, 3), np.uint8))
    with pytest.raises(ValueError, match="meshes but"):
        renderer.render_scene([mesh], [], make_K())


def test_too_large_image_is_refused(renderer):
    with pytest.raises(RendererError, match="max framebuffer size"):
        Renderer(renderer.max_size + 1, 8)


def test_context_failure_is_explained(monkeypatch):
    import moderngl

    def fail(**kwargs):
        raise Exception("eglGetDisplay failed")

    monkeypatch.setattr(moderngl, "create_standalone_context", fail)
    with pytest.raises(RendererError, match="libegl1"):
        Renderer(64, 64)


def test_light_random_is_valid():
    rng = np.random.default_rng(0)
    for _ in range(20):
        light = Light.random(rng)
        assert abs(np.linalg.norm(light.direction) - 1) < 1e-9 and light.direction[2] < 0  # camera side
        assert 0 < light.ambient < 1 and 0 < light.diffuse < 1 and light.colour.max() == 1.0
