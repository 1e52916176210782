"""A CPU ray caster for test images made another way than ``templates/renderer.py`` (issue 21).

It shares no code with the project's moderngl renderer, and its conventions differ on purpose:

- Pixel centres at (u + 0.5, v + 0.5), as BlenderProc and the BOP toolkit's renderer: pixel (u, v) is the ray
  ``K^-1 [u + 0.5, v + 0.5, 1]`` of the K given to this module. :func:`opencv_K` restates such a K for OpenCV's
  centres (cx and cy minus 0.5), which is what a BOP file must hold so that a reader casting ``K^-1 [u, v, 1]``
  gets the same rays; :func:`corner_K` goes the other way.
- Geometry: every pixel's ray is intersected with the triangles whose projected box holds the pixel centre (a
  screen-space binning, vectorised in numpy, in chunks); depth = z of the nearest hit; barycentric weights come from
  the ray's 3D intersection (perspective-correct by construction). One ray per pixel, two-sided (no back-face
  culling). Triangles with a vertex at z <= ``near`` are dropped: scenes keep every object in front of the camera.
- Normals per triangle corner: the area-weighted normal of the vertex (welded by position) where it lies within
  ``crease_deg`` of the face normal, else the face normal (sharp box edges, smooth curved parts).
- Shading (:meth:`RayCaster.shade`): Blinn-Phong from 1-3 point lights in the camera frame with inverse-square
  falloff (normalised at a reference distance), plus ambient, in linear light: the sRGB albedo is linearised, lit,
  scaled by an exposure, clipped and encoded back to sRGB. Each object has its own specular strength and shininess.
- Albedo: the texture sampled bilinearly (wrap-around) through the mesh's UVs (OpenGL UVs, v up; texture row 0 at
  the top), from one pre-filtered level of a 2x pyramid per object and image, chosen from the texel-to-pixel ratio;
  else the interpolated vertex colours; else flat grey.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field

import numpy as np

from opformer_mf.templates.mesh import DEFAULT_GREY, Mesh

__all__ = ["Hits", "Lighting", "Material", "PointLight", "RayCaster", "composite", "corner_K", "opencv_K"]


def opencv_K(K_corner: np.ndarray) -> np.ndarray:
    """K [3,3] for OpenCV pixel centres (pixel (u, v) = ray K^-1 [u, v, 1]) of a camera whose K has pixel centres at
    (u + 0.5, v + 0.5): the principal point moves by -0.5 px on both axes."""
    K = np.array(K_corner, np.float64)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def corner_K(K_opencv: np.ndarray) -> np.ndarray:
    """Inverse of :func:`opencv_K`."""
    K = np.array(K_opencv, np.float64)
    K[0, 2] += 0.5
    K[1, 2] += 0.5
    return K


@dataclass
class Hits:
    """The nearest surface of one mesh on every pixel's ray."""

    depth: np.ndarray  # [H, W] float32 mm (z in the camera frame), 0 = no hit
    face: np.ndarray  # [H, W] int32 triangle index, -1 = no hit
    bary: np.ndarray  # [H, W, 2] float32 weights of the triangle's corners 1 and 2 (corner 0: 1 - sum)


@dataclass
class PointLight:
    position: np.ndarray  # [3] camera frame, mm
    colour: np.ndarray  # [3] linear RGB intensity at the lighting's ref_distance


@dataclass
class Lighting:
    lights: list[PointLight]
    ambient: np.ndarray = field(default_factory=lambda: np.full(3, 0.15))  # [3] linear RGB
    ref_distance: float = 1000.0  # mm at which a light delivers its colour
    exposure: float = 1.0


@dataclass
class Material:
    specular: float = 0.3  # Blinn-Phong highlight strength (0 = matte)
    shininess: float = 40.0  # exponent: larger = smaller, sharper highlight


@dataclass
class _MeshData:
    corner_normals: np.ndarray  # [F, 3, 3] float32, object frame
    pyramid: list[np.ndarray] = field(default_factory=list)  # linear-light textures, level 0 = full size


def composite(hits: list[Hits]) -> tuple[np.ndarray, np.ndarray]:
    """(depth [H,W] float32 mm, instance [H,W] int32: index of the nearest object, -1 = background) of several
    objects cast alone."""
    z = np.stack([np.where(h.depth > 0, h.depth, np.inf) for h in hits])
    inst = np.argmin(z, 0).astype(np.int32)
    depth = np.take_along_axis(z, inst[None], 0)[0]
    miss = ~np.isfinite(depth)
    inst[miss] = -1
    depth[miss] = 0.0
    return depth.astype(np.float32), inst


def _corner_normals(mesh: Mesh, crease_deg: float) -> np.ndarray:
    v = mesh.vertices.astype(np.float64)
    f = mesh.faces.astype(np.int64)
    scale = max(float(np.ptp(v, 0).max()), 1e-9) * 1e-6
    _, pid = np.unique(np.round((v - v.min(0)) / scale).astype(np.int64), axis=0, return_inverse=True)
    pid = pid.reshape(-1)
    tri = v[f]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 x area: area-weighted sums
    acc = np.zeros((int(pid.max()) + 1, 3))
    for c in range(3):
        np.add.at(acc, pid[f[:, c]], fn)
    fn_u = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-30)
    vn = acc[pid[f]]
    vn /= np.maximum(np.linalg.norm(vn, axis=2, keepdims=True), 1e-30)
    sharp = (vn * fn_u[:, None]).sum(-1) < np.cos(np.deg2rad(crease_deg))
    vn[sharp] = np.broadcast_to(fn_u[:, None], vn.shape)[sharp]
    return vn.astype(np.float32)


def _srgb_to_linear(x: np.ndarray) -> np.ndarray:
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def _linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def _area2(a: np.ndarray, b: np.ndarray) -> float:
    """Sum of |a x b| over rows of 2D vectors a, b [M, 2] (twice the triangles' total area)."""
    return float(np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum())


def _sample_bilinear(tex: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """[M, 3] bilinear samples of tex [h, w, 3] at OpenGL UVs [M, 2] (v up), wrapping around."""
    h, w = tex.shape[:2]
    x = uv[:, 0].astype(np.float64) * w - 0.5
    y = (1.0 - uv[:, 1].astype(np.float64)) * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64) % w, y0.astype(np.int64) % h
    x1, y1 = (x0 + 1) % w, (y0 + 1) % h
    top = tex[y0, x0] * (1 - fx) + tex[y0, x1] * fx
    bottom = tex[y1, x0] * (1 - fx) + tex[y1, x1] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


class RayCaster:
    """Casts one ray per pixel of a width x height image at meshes; shades hits (see the module docstring).

    ``render_depth`` has the call shape of the project renderer's (mesh, K or [B] Ks, [B] poses) -> [B, H, W], so
    the ground-truth helpers of ``synthetic.bop_synth`` accept either; K is always in this module's convention."""

    def __init__(self, width: int, height: int, crease_deg: float = 40.0, near: float = 1e-3,
                 max_candidates: int = 1 << 21) -> None:
        if int(width) < 1 or int(height) < 1:
            raise ValueError(f"ray caster: image size must be positive, got {width}x{height}")
        self.width, self.height = int(width), int(height)
        self.crease_deg, self.near, self.max_candidates = float(crease_deg), float(near), int(max_candidates)
        self._data: weakref.WeakKeyDictionary[Mesh, _MeshData] = weakref.WeakKeyDictionary()

    def _mesh_data(self, mesh: Mesh) -> _MeshData:
        d = self._data.get(mesh)
        if d is None:
            if mesh.num_faces == 0:
                raise ValueError(f"ray caster: {mesh.name or 'mesh'} has no faces")
            d = self._data[mesh] = _MeshData(_corner_normals(mesh, self.crease_deg))
        return d

    def _texture_level(self, mesh: Mesh, level: int) -> np.ndarray:
        import cv2

        pyr = self._mesh_data(mesh).pyramid
        if not pyr:
            pyr.append(_srgb_to_linear(mesh.texture.astype(np.float32) / 255.0))
        while len(pyr) <= level and min(pyr[-1].shape[:2]) > 1:
            pyr.append(cv2.pyrDown(pyr[-1]))
        return pyr[min(level, len(pyr) - 1)]

    # -- geometry --
    def cast(self, mesh: Mesh, K: np.ndarray, T: np.ndarray) -> Hits:
        """The nearest hit of ``mesh`` at pose T [4,4] (T_cam_from_obj, mm) on every pixel's ray of camera K [3,3]."""
        self._mesh_data(mesh)  # checks the mesh
        W, H = self.width, self.height
        K = np.asarray(K, np.float64)
        T = np.asarray(T, np.float64)
        tri = (mesh.vertices.astype(np.float64) @ T[:3, :3].T + T[:3, 3])[mesh.faces]  # [F, 3, 3] camera frame
        ok = (tri[..., 2] > self.near).all(1)
        fid = np.flatnonzero(ok)
        tri = tri[fid]
        xy = (tri @ K.T)[..., :2] / tri[..., 2:3]  # [F, 3, 2] continuous image coordinates
        lo = np.ceil(xy.min(1) - 0.5 - 1e-7).astype(np.int64)  # first pixel whose centre u + 0.5 >= min
        hi = np.floor(xy.max(1) - 0.5 + 1e-7).astype(np.int64)
        lo = np.maximum(lo, 0)
        hi = np.minimum(hi, [W - 1, H - 1])
        span = np.maximum(hi - lo + 1, 0)
        count = span[:, 0] * span[:, 1]
        # Per face: n12, n20 (edge planes through the camera centre) and N = (v1 - v0) x (v2 - v0), c = N . v0.
        n12 = np.cross(tri[:, 1], tri[:, 2])
        n20 = np.cross(tri[:, 2], tri[:, 0])
        n01 = np.cross(tri[:, 0], tri[:, 1])
        N = n12 + n20 + n01
        planes = np.concatenate([n20, n01, N, (N * tri[:, 0]).sum(1, keepdims=True)], 1)  # [F, 10]
        depth = np.full(H * W, np.inf)
        face = np.full(H * W, -1, np.int64)
        bary = np.zeros((H * W, 2))
        Kinv = np.linalg.inv(K)
        todo = np.flatnonzero(count > 0)
        cum = np.cumsum(count[todo])
        s = 0
        while s < len(todo):
            base = cum[s - 1] if s else 0
            e = max(int(np.searchsorted(cum, base + self.max_candidates, "right")), s + 1)
            self._cast_chunk(todo[s:e], lo, span, count, planes, Kinv, depth, face, bary)
            s = e
        hit = face >= 0
        out_face = np.where(hit, fid[np.maximum(face, 0)], -1).astype(np.int32)
        return Hits(np.where(hit, depth, 0.0).astype(np.float32).reshape(H, W), out_face.reshape(H, W),
                    bary.astype(np.float32).reshape(H, W, 2))

    def _cast_chunk(self, f: np.ndarray, lo, span, count, planes, Kinv, depth, face, bary) -> None:
        """Intersect the rays of the pixels in the boxes of faces f; keep the nearest hit per pixel in the buffers."""
        c = count[f]
        fi = np.repeat(f, c)
        off = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
        nx = np.repeat(span[f, 0], c)
        u = np.repeat(lo[f, 0], c) + off % nx
        v = np.repeat(lo[f, 1], c) + off // nx
        dx = Kinv[0, 0] * (u + 0.5) + Kinv[0, 1] * (v + 0.5) + Kinv[0, 2]  # ray direction (dx, dy, 1)
        dy = Kinv[1, 1] * (v + 0.5) + Kinv[1, 2]
        p = planes[fi]
        dn = dx * p[:, 6] + dy * p[:, 7] + p[:, 8]
        good = np.abs(dn) > 1e-12 * np.abs(p[:, 6:9]).sum(1)
        dn = np.where(good, dn, 1.0)
        b1 = (dx * p[:, 0] + dy * p[:, 1] + p[:, 2]) / dn
        b2 = (dx * p[:, 3] + dy * p[:, 4] + p[:, 5]) / dn
        z = p[:, 9] / dn
        eps = -1e-9
        keep = good & (b1 >= eps) & (b2 >= eps) & (1.0 - b1 - b2 >= eps) & (z > self.near)
        if not keep.any():
            return
        pix = (v * self.width + u)[keep]
        z, fi, b1, b2 = z[keep], fi[keep], b1[keep], b2[keep]
        np.minimum.at(depth, pix, z)
        win = np.flatnonzero(z <= depth[pix])
        _, first = np.unique(pix[win], return_index=True)
        win = win[first]
        face[pix[win]] = fi[win]
        bary[pix[win], 0], bary[pix[win], 1] = b1[win], b2[win]

    def render_depth(self, mesh: Mesh, K: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """[B, H, W] float32 mm depth (0 = none) of ``mesh`` at poses [B,4,4] (or [4,4]), K [3,3] or [B,3,3]."""
        T = np.asarray(poses, np.float64).reshape(-1, 4, 4)
        Ks = np.broadcast_to(np.asarray(K, np.float64).reshape(-1, 3, 3), (len(T), 3, 3))
        return np.stack([self.cast(mesh, k, t).depth for k, t in zip(Ks, T)])

    # -- shading --
    def _albedo(self, mesh: Mesh, f: np.ndarray, w: np.ndarray, K: np.ndarray, T: np.ndarray) -> np.ndarray:
        """[M, 3] linear albedo at the hits (faces f [M], corner weights w [M, 3])."""
        corners = mesh.faces[f]
        if mesh.is_textured:
            uv = (mesh.uvs[corners] * w[..., None]).sum(1)
            return _sample_bilinear(self._texture_level(mesh, self._mip_level(mesh, np.unique(f), K, T)), uv)
        if mesh.vertex_colors is not None:
            return _srgb_to_linear(np.clip((mesh.vertex_colors[corners] * w[..., None]).sum(1), 0, 1))
        return np.full((len(f), 3), _srgb_to_linear(np.float32(DEFAULT_GREY)), np.float32)

    def _mip_level(self, mesh: Mesh, faces: np.ndarray, K: np.ndarray, T: np.ndarray) -> int:
        """Pyramid level whose texel footprint matches a pixel on the visible faces (texel/pixel area ratio)."""
        h, w = mesh.texture.shape[:2]
        uv = mesh.uvs[mesh.faces[faces]].astype(np.float64) * [w, h]
        a_tex = _area2(uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0])
        p = mesh.vertices[mesh.faces[faces]].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        xy = (p @ K.T)[..., :2] / p[..., 2:3]
        a_img = _area2(xy[:, 1] - xy[:, 0], xy[:, 2] - xy[:, 0])
        return int(np.clip(np.floor(0.5 * np.log2(max(a_tex, 1e-9) / max(a_img, 1e-9))), 0, 12))

    def shade(self, meshes: list[Mesh], poses: list[np.ndarray], K: np.ndarray, hits: list[Hits],
              instance: np.ndarray, depth: np.ndarray, lighting: Lighting, materials: list[Material],
              background: np.ndarray) -> np.ndarray:
        """[H, W, 3] float32 sRGB in [0, 1]: the visible surface of each object lit by ``lighting``; ``background``
        ([H, W, 3] uint8) elsewhere. hits / instance / depth: from :meth:`cast` and :func:`composite`."""
        out = background.astype(np.float32) / 255.0
        Kinv = np.linalg.inv(np.asarray(K, np.float64))
        for j, (mesh, T, hit, mat) in enumerate(zip(meshes, poses, hits, materials)):
            vs, us = np.nonzero(instance == j)
            if not len(vs):
                continue
            T = np.asarray(T, np.float64)
            f = hit.face[vs, us]
            b = hit.bary[vs, us].astype(np.float64)
            w = np.concatenate([1.0 - b.sum(1, keepdims=True), b], 1)  # [M, 3]
            n = (self._mesh_data(mesh).corner_normals[f] * w[..., None]).sum(1) @ T[:3, :3].T
            P = depth[vs, us, None] * (np.stack([us + 0.5, vs + 0.5, np.ones(len(us))], 1) @ Kinv.T)
            view = -P / np.linalg.norm(P, axis=1, keepdims=True)
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
            n *= np.sign((n * view).sum(1, keepdims=True) + 1e-12)  # two-sided: face the viewer
            diffuse = np.broadcast_to(np.asarray(lighting.ambient, np.float64), n.shape).copy()
            spec = np.zeros_like(n)
            for light in lighting.lights:
                L = np.asarray(light.position, np.float64) - P
                dist = np.linalg.norm(L, axis=1, keepdims=True)
                L /= dist
                fall = (lighting.ref_distance / dist) ** 2 * np.asarray(light.colour, np.float64)
                ndl = np.clip((n * L).sum(1, keepdims=True), 0.0, None)
                half = L + view
                half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-12)
                ndh = np.clip((n * half).sum(1, keepdims=True), 0.0, None)
                diffuse += fall * ndl
                spec += fall * (ndh ** mat.shininess) * (ndl > 0)
            lin = self._albedo(mesh, f, w, K, T) * diffuse + mat.specular * spec
            out[vs, us] = _linear_to_srgb(lighting.exposure * lin)
        return out
