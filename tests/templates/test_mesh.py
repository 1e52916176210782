"""Mesh container, loader (OBJ/MTL/PNG, PLY colours, BOP PLY, GLB) with its errors, diameter, procedural objects."""

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy.spatial import cKDTree

from opformer_mf.templates.mesh import DEFAULT_GREY, Mesh, MeshError, load_mesh, mesh_diameter
from opformer_mf.synthetic.procedural import KINDS, make_checker_mesh, make_textured_object
from opformer_mf.templates.renderer import is_closed_outward


def write_obj(path, mesh, mtl="m.mtl", texture="tex.png", write_texture=True):
    if write_texture:
        Image.fromarray(mesh.texture).save(path.parent / texture)
    (path.parent / mtl).write_text(f"newmtl mat0\nKd 0.8 0.8 0.8\nmap_Kd {texture}\n")
    lines = [f"mtllib {mtl}"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in mesh.uvs]
    lines += ["usemtl mat0"] + [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in mesh.faces + 1]
    path.write_text("\n".join(lines) + "\n")


def write_bop_ply(path, mesh, texture="obj_000001.png"):
    """A BOP-toolkit style textured model: per-vertex normals and texture_u/v, `comment TextureFile`."""
    Image.fromarray(mesh.texture).save(path.parent / texture)
    head = [
        "ply", "format ascii 1.0", f"comment TextureFile {texture}", f"element vertex {len(mesh.vertices)}",
        *[f"property float {p}" for p in ("x", "y", "z", "nx", "ny", "nz", "texture_u", "texture_v")],
        f"element face {len(mesh.faces)}", "property list uchar int vertex_indices", "end_header",
    ]
    body = [f"{x} {y} {z} 0 0 1 {u} {v}" for (x, y, z), (u, v) in zip(mesh.vertices, mesh.uvs)]
    body += [f"3 {a} {b} {c}" for a, b, c in mesh.faces]
    path.write_text("\n".join(head + body) + "\n")


def same_surface_points(a: Mesh, b: Mesh, tol=1e-3):
    """Every (vertex, uv) of b is a (vertex, uv) of a: loaders may reorder / split but not change them."""
    d, _ = cKDTree(np.c_[a.vertices, a.uvs * 1000]).query(np.c_[b.vertices, b.uvs * 1000])
    return d.max() < tol


@pytest.fixture
def checker_box():
    return make_checker_mesh(100.0, kind="box", texture_px=128)


# --------------------------------------------------------------------------------------------------------------------
# loading


def test_obj_mtl_png(tmp_path, checker_box):
    write_obj(tmp_path / "m.obj", checker_box)
    m = load_mesh(tmp_path / "m.obj")
    np.testing.assert_array_equal(m.texture, checker_box.texture)  # Kd 0.8 next to map_Kd is ignored
    assert same_surface_points(checker_box, m) and m.num_faces == checker_box.num_faces
    assert m.vertices.dtype == np.float32 and m.faces.dtype == np.int32 and m.uvs.dtype == np.float32


def test_obj_with_missing_texture_is_an_error(tmp_path, checker_box):
    write_obj(tmp_path / "m.obj", checker_box, write_texture=False)
    with pytest.raises(MeshError, match=r"m\.obj.*tex\.png"):
        load_mesh(tmp_path / "m.obj")


def test_ply_vertex_colours(tmp_path):
    tm = trimesh.creation.icosphere(2, radius=50.0)
    cols = np.random.default_rng(0).integers(0, 256, (len(tm.vertices), 3), dtype=np.uint8)
    tm.visual = trimesh.visual.ColorVisuals(tm, vertex_colors=np.c_[cols, np.full(len(cols), 255)])
    tm.export(tmp_path / "c.ply")
    m = load_mesh(tmp_path / "c.ply")
    assert m.texture is None
    # Map loaded vertices back to the originals and compare colours exactly (8-bit round trip).
    _, idx = cKDTree(tm.vertices).query(m.vertices)
    np.testing.assert_allclose(m.vertex_colors * 255, cols[idx], atol=1e-3)


def test_bop_ply_texture_uv(tmp_path, checker_box):
    write_bop_ply(tmp_path / "obj_000001.ply", checker_box)
    m = load_mesh(tmp_path / "obj_000001.ply")
    assert m.is_textured
    np.testing.assert_array_equal(m.texture, checker_box.texture)
    assert same_surface_points(checker_box, m)


def test_glb_single_texture_and_node_transform(tmp_path, checker_box):
    mat = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(checker_box.texture),
                                              baseColorFactor=[255, 255, 255, 255])
    tm = trimesh.Trimesh(checker_box.vertices, checker_box.faces,
                         visual=trimesh.visual.TextureVisuals(uv=checker_box.uvs, material=mat), process=False)
    scene = trimesh.Scene()
    T = np.eye(4)
    T[:3, 3] = [10.0, 20.0, 30.0]
    scene.add_geometry(tm, transform=T)
    scene.export(tmp_path / "t.glb")
    m = load_mesh(tmp_path / "t.glb")
    np.testing.assert_array_equal(m.texture, checker_box.texture)
    moved = Mesh(checker_box.vertices + T[:3, 3], checker_box.faces, None, checker_box.uvs, checker_box.texture)
    assert same_surface_points(moved, m)


def test_glb_two_materials_are_packed_into_one_atlas(tmp_path):
    a = make_textured_object(0, "box", faces_target=300, texture_size=64)
    b = make_textured_object(1, "torus", faces_target=300, texture_size=96)
    scene = trimesh.Scene()
    for k, mesh in enumerate((a, b)):
        mat = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(mesh.texture),
                                                  baseColorFactor=[255, 255, 255, 255])
        vis = trimesh.visual.TextureVisuals(uv=mesh.uvs, material=mat)
        scene.add_geometry(trimesh.Trimesh(mesh.vertices + [300.0 * k, 0, 0], mesh.faces, visual=vis, process=False))
    scene.export(tmp_path / "two.glb")
    m = load_mesh(tmp_path / "two.glb")
    assert m.is_textured and m.num_faces == a.num_faces + b.num_faces

    def texel(img, uv):  # nearest texel, row 0 = top
        h, w = img.shape[:2]
        return img[np.clip(((1 - uv[:, 1]) * h).astype(int), 0, h - 1), np.clip((uv[:, 0] * w).astype(int), 0, w - 1)]

    # Vertex order is kept within each part (parts may come in any order), and each vertex sees the same texel in the
    # atlas as in its own texture.
    for mesh, off, other in ((a, 0.0, b), (b, 300.0, a)):
        start = 0 if np.allclose(m.vertices[0], mesh.vertices[0] + [off, 0, 0], atol=1e-4) else other.num_vertices
        sl = slice(start, start + mesh.num_vertices)
        np.testing.assert_allclose(m.vertices[sl], mesh.vertices + [off, 0, 0], atol=1e-4)
        diff = np.abs(texel(mesh.texture, mesh.uvs).astype(int) - texel(m.texture, m.uvs[sl]).astype(int)).max(1)
        assert np.mean(diff <= 2) > 0.95  # nearest-texel lookups exactly on texel borders may pick a neighbour


def test_uncoloured_mesh_gets_grey(tmp_path):
    trimesh.creation.box(extents=[50, 60, 70]).export(tmp_path / "b.stl")
    m = load_mesh(tmp_path / "b.stl")
    assert m.texture is None and m.uvs is None
    np.testing.assert_allclose(m.vertex_colors, DEFAULT_GREY)
    np.testing.assert_allclose(m.bbox_center(), 0.0, atol=1e-5)
    np.testing.assert_allclose(m.bounding_radius(), np.linalg.norm([25, 30, 35]), rtol=1e-6)


def test_units(tmp_path):
    trimesh.creation.box(extents=[0.05, 0.06, 0.07]).export(tmp_path / "metres.stl")
    with pytest.raises(MeshError, match=r"metres\.stl.*--units m"):
        load_mesh(tmp_path / "metres.stl")
    for units in ("m", "auto"):
        m = load_mesh(tmp_path / "metres.stl", units=units)
        np.testing.assert_allclose(m.vertices.max(0) - m.vertices.min(0), [50, 60, 70], rtol=1e-5)
    trimesh.creation.box(extents=[50, 60, 70]).export(tmp_path / "mm.stl")
    np.testing.assert_allclose(np.ptp(load_mesh(tmp_path / "mm.stl", units="auto").vertices, 0), [50, 60, 70],
                               rtol=1e-6)
    with pytest.raises(MeshError, match="units must be"):
        load_mesh(tmp_path / "mm.stl", units="inch")


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.obj"):
        load_mesh(tmp_path / "nope.obj")
    with pytest.raises(MeshError, match="not found"):
        load_mesh(tmp_path / "nope.obj")


def test_file_too_big(tmp_path):
    trimesh.creation.box(extents=[50, 60, 70]).export(tmp_path / "b.ply")
    with pytest.raises(MeshError, match=r"b\.ply.*limit"):
        load_mesh(tmp_path / "b.ply", max_bytes=100)


@pytest.mark.parametrize("name,content", [
    ("junk.ply", b"\x00\x01garbage" * 50),
    ("junk.glb", b"glTF not really" * 20),
    ("notes.txt", b"hello"),
])
def test_not_a_mesh(tmp_path, name, content):
    (tmp_path / name).write_bytes(content)
    with pytest.raises(MeshError, match=name.replace(".", r"\.")):
        load_mesh(tmp_path / name)


def test_empty_and_pointcloud(tmp_path):
    (tmp_path / "empty.obj").write_text("# nothing here\n")
    with pytest.raises(MeshError, match=r"empty\.obj.*empty"):
        load_mesh(tmp_path / "empty.obj")
    (tmp_path / "pts.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
        "0 0 0\n10 0 0\n0 10 0\n")
    with pytest.raises(MeshError, match=r"pts\.ply.*(point cloud|empty)"):
        load_mesh(tmp_path / "pts.ply")
    (tmp_path / "zero.bin").write_bytes(b"")
    with pytest.raises(MeshError, match="empty file"):
        load_mesh(tmp_path / "zero.bin")


def test_zero_area_faces(tmp_path):
    # Only degenerate faces (collinear and repeated vertices) -> error.
    (tmp_path / "flat.obj").write_text("v 0 0 0\nv 10 0 0\nv 20 0 0\nv 0 10 0\nf 1 2 3\nf 1 1 4\n")
    with pytest.raises(MeshError, match=r"flat\.obj.*zero area"):
        load_mesh(tmp_path / "flat.obj")
    # Mixed -> the degenerate ones are dropped, the rest kept, unreferenced vertices removed.
    (tmp_path / "mixed.obj").write_text("v 0 0 0\nv 10 0 0\nv 20 0 0\nv 0 10 0\nv 5 5 5\nf 1 2 3\nf 1 2 4\nf 2 4 5\n")
    m = load_mesh(tmp_path / "mixed.obj", units="mm")
    assert m.num_faces == 2 and m.num_vertices == 4 and (m.face_areas() > 0).all()


def test_nan_vertices(tmp_path):
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv 10 0 0\nv nan 10 0\nv 0 10 10\nf 1 2 3\nf 1 2 4\n")
    with pytest.raises(MeshError, match=r"nan\.obj.*NaN"):
        load_mesh(tmp_path / "nan.obj")


def test_mesh_validates_arrays():
    with pytest.raises(MeshError, match="out of range"):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 3]]))
    with pytest.raises(MeshError, match="together"):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), uvs=np.zeros((3, 2)))
    with pytest.raises(MeshError, match="vertex_colors"):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), vertex_colors=np.zeros((2, 3)))


# --------------------------------------------------------------------------------------------------------------------
# diameter and procedural objects


def brute_diameter(v):
    v = np.asarray(v, np.float64)
    return np.sqrt(((v[:, None] - v[None]) ** 2).sum(-1).max())


def test_diameter_exact_small_and_large():
    rng = np.random.default_rng(0)
    small = rng.normal(size=(500, 3)) * [30, 10, 5]
    mesh = Mesh(small, np.array([[0, 1, 2]]))
    assert mesh.diameter() == pytest.approx(brute_diameter(mesh.vertices), rel=1e-12)
    # Large and near-spherical: the pruned search must still be exact (compare with brute force on the hull).
    big = rng.normal(size=(20000, 3))
    big = big / np.linalg.norm(big, axis=1, keepdims=True) * (50 + rng.random((len(big), 1)))
    from scipy.spatial import ConvexHull

    hull = big[ConvexHull(big).vertices]
    assert len(hull) > 2048
    assert mesh_diameter(big) == pytest.approx(brute_diameter(hull), rel=1e-12)


@pytest.mark.parametrize("kind", KINDS)
def test_procedural_objects(kind):
    m = make_textured_object(11, kind, size_mm=120.0, faces_target=4000)
    assert m.is_textured and m.texture.shape == (512, 512, 3)
    assert 0.5 * 4000 < m.num_faces < 1.6 * 4000
    assert m.uvs.min() >= 0 and m.uvs.max() <= 1
    assert 2 * m.bounding_radius() == pytest.approx(120.0, rel=1e-5)
    np.testing.assert_allclose(m.bbox_center(), 0.0, atol=1e-3)
    assert (m.face_areas() > 0).all() and is_closed_outward(m.vertices, m.faces)
    # Informative texture: many colours, not flat.
    assert m.texture.std() > 25 and len(np.unique(m.texture.reshape(-1, 3)[::7], axis=0)) > 200
    again = make_textured_object(11, kind, size_mm=120.0, faces_target=4000)
    np.testing.assert_array_equal(again.vertices, m.vertices)
    np.testing.assert_array_equal(again.texture, m.texture)
    other = make_textured_object(12, kind, size_mm=120.0, faces_target=4000)
    assert not np.array_equal(other.texture, m.texture)


def test_procedural_default_kind_and_bad_kind():
    kinds = {make_textured_object(s, faces_target=200, texture_size=64).name.split("_")[1] for s in range(30)}
    assert kinds == set(KINDS)
    with pytest.raises(ValueError, match="kind"):
        make_textured_object(0, "teapot")
