"""Headless OpenGL rasteriser for CAD templates and synthetic scenes (moderngl + EGL).

Geometry is exact by construction: camera-space depth and object-space coordinates are vertex attributes written into
float32 colour attachments, so each pixel holds the perspective-correct interpolation of the surface point on that
pixel's ray (no inversion of a non-linear depth buffer). The depth buffer is used only for visibility.

Camera model: OpenCV (x right, y down, z forward), pixel (u, v) integer = ray K^-1 [u, v, 1]. GL samples a fragment of
window pixel (i, j) at (i + 0.5, j + 0.5); `projection_from_K` shifts the principal point by +0.5 px so that sample lies
on ray (u, v) = (i, j). We also do NOT flip y: image row v is rendered to GL row v, i.e. the picture is upside down in
GL's bottom-up convention, which makes glReadPixels' bottom-first rows come out top-first with no copy.

Batches: views are tiled down the rows of one tall framebuffer (one viewport + scissor per view) and read back with one
glReadPixels per attachment straight into the output arrays, so a batch of B views costs ceil(B / views_per_chunk)
syncs. Vertex buffers, crease-aware normals and textures are cached per Mesh object.

Not thread-safe: use one Renderer per thread. Meshes are treated as immutable once rendered; call `forget(mesh)` after
editing one in place.
"""

from __future__ import annotations

import logging
import weakref
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from .mesh import Mesh

log = logging.getLogger(__name__)


class RendererError(RuntimeError):
    """The GL context or a GL resource could not be created / used."""


# --------------------------------------------------------------------------------------------------------------------
# lighting and outputs


@dataclass
class Light:
    """Directional light in the camera frame: colour = albedo * colour_light * (ambient + diffuse * max(n.l, 0))
    + specular * colour_light * max(n.h, 0) ^ shininess (Blinn-Phong, h = half vector of light and view; off at the
    default specular = 0, which renders exactly the Lambertian image)."""

    direction: np.ndarray = field(default_factory=lambda: np.array([0.0, -0.3, -1.0]))  # from surface towards light
    ambient: float = 0.35
    diffuse: float = 0.65
    colour: np.ndarray = field(default_factory=lambda: np.ones(3))
    specular: float = 0.0  # highlight strength (0 = matte)
    shininess: float = 32.0  # Blinn-Phong exponent (larger = smaller, sharper highlight)

    def __post_init__(self) -> None:
        d = np.asarray(self.direction, np.float64).reshape(3)
        n = np.linalg.norm(d)
        if not np.isfinite(n) or n == 0:
            raise ValueError(f"Light.direction must be a non-zero 3-vector, got {self.direction}")
        self.direction = d / n
        self.colour = np.asarray(self.colour, np.float64).reshape(3)

    @staticmethod
    def random(rng: np.random.Generator) -> Light:
        """Training-time light: within 70 deg of the viewing axis (camera side), random strength and a mild tint."""
        theta = np.deg2rad(rng.uniform(0.0, 70.0))
        phi = rng.uniform(0.0, 2 * np.pi)
        d = np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), -np.cos(theta)])
        tint = 1.0 - rng.uniform(0.0, 0.15, size=3)
        return Light(
            d, ambient=float(rng.uniform(0.15, 0.5)), diffuse=float(rng.uniform(0.4, 0.9)), colour=tint / tint.max()
        )


@dataclass
class RenderOutput:
    rgb: np.ndarray  # [B, H, W, 3] uint8
    depth: np.ndarray  # [B, H, W] float32 mm, 0 where no surface
    xyz: np.ndarray  # [B, H, W, 3] float32 object coordinates (mm) of the visible surface, 0 outside
    mask: np.ndarray = field(init=False)  # [B, H, W] bool == depth > 0

    def __post_init__(self) -> None:
        self.mask = self.depth > 0

    def nocs(self, center: np.ndarray, radius: float) -> np.ndarray:
        """[B, H, W, 3] float32: (xyz - center) / (2 radius) + 0.5 on the mask, 0 outside
        (NOCS, docs/CONVENTIONS.md)."""
        return _nocs(self.xyz, self.mask, np.asarray(center, np.float32), float(radius))

    def __len__(self) -> int:
        return len(self.depth)


@dataclass
class SceneRenderOutput:
    rgb: np.ndarray  # [H, W, 3] uint8
    depth: np.ndarray  # [H, W] float32 mm, 0 = no surface
    instance: np.ndarray  # [H, W] int32, -1 = background, i = index into the meshes passed to render_scene
    xyz: np.ndarray  # [H, W, 3] float32 coordinates of each pixel's own object, in that object's frame (mm)
    mask: np.ndarray = field(init=False)  # [H, W] bool, any object (== depth > 0)

    def __post_init__(self) -> None:
        self.mask = self.instance >= 0

    def nocs(self, centers: list[np.ndarray], radii: list[float]) -> np.ndarray:
        """[H, W, 3] float32 NOCS of each pixel in its own object's frame (centers/radii per mesh), 0 on background."""
        out = np.zeros_like(self.xyz)
        for i, (c, r) in enumerate(zip(centers, radii)):
            sel = self.instance == i
            out[sel] = _nocs(self.xyz[sel], np.ones(int(sel.sum()), bool), np.asarray(c, np.float32), float(r))
        return out

    def mask_visib(self, i: int) -> np.ndarray:  # [H, W] bool, visible part of object i
        return self.instance == i


def _nocs(xyz: np.ndarray, mask: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    if radius <= 0:
        raise ValueError(f"NOCS radius must be > 0, got {radius}")
    out = (xyz - center) * np.float32(0.5 / radius) + np.float32(0.5)
    out[~mask] = 0.0
    return out


# --------------------------------------------------------------------------------------------------------------------
# projection


def projection_from_K(K: np.ndarray, width: int, height: int, near: float, far: float) -> np.ndarray:
    """OpenGL clip matrix [4,4] float64 for an OpenCV camera, acting on camera-frame points (z forward, y down).

    Window x of a point = u + 0.5 and window y = v + 0.5 (no y flip, see module doc), where (u, v) = its OpenCV pixel,
    so the fragment GL samples at the centre of window pixel (i, j) is exactly the surface on ray K^-1 [i, j, 1].
    Clip w = z (not -z: the camera looks down +z). NDC z maps [near, far] -> [-1, 1], GL_LESS visibility.
    """
    K = np.asarray(K, np.float64)
    fx, s, cx = K[0, 0], K[0, 1], K[0, 2]
    fy, cy = K[1, 1], K[1, 2]
    W, H = float(width), float(height)
    P = np.zeros((4, 4))
    P[0, 0], P[0, 1], P[0, 2] = 2 * fx / W, 2 * s / W, 2 * (cx + 0.5) / W - 1
    P[1, 1], P[1, 2] = 2 * fy / H, 2 * (cy + 0.5) / H - 1
    P[2, 2], P[2, 3] = (far + near) / (far - near), -2 * far * near / (far - near)
    P[3, 2] = 1.0
    return P


def _near_far(z_center: np.ndarray, radius: np.ndarray | float) -> tuple[float, float]:
    """Tight clip range around bounding spheres (centre depths z_center [N], radii [N] mm): good depth precision."""
    z_center = np.asarray(z_center, np.float64)
    far = float((z_center + radius).max()) * 1.01 + 1.0
    near = float((z_center - radius).min()) * 0.99 - 1.0
    # Camera inside/behind a bounding sphere: keep far/near <= 1e4 so a 24-bit depth buffer still resolves
    # ~0.01% of far.
    near = max(near, far * 1e-4, 1e-3)
    return near, max(far, near * 1.001 + 1e-3)


# --------------------------------------------------------------------------------------------------------------------
# normals


def weld_ids(vertices: np.ndarray, rel_tol: float = 1e-7) -> np.ndarray:
    """[V] int64 ids equal for vertices at the same position (to rel_tol x bbox diagonal; seams of parametric
    surfaces differ by rounding only)."""
    v = np.asarray(vertices, np.float64)
    if len(v) == 0:
        return np.zeros(0, np.int64)
    q = max(float(np.linalg.norm(v.max(0) - v.min(0))), 1e-30) * rel_tol
    key = np.round((v - v.min(0)) / q).astype(np.int64)
    _, pid = np.unique(key, axis=0, return_inverse=True)
    return pid.reshape(-1)


def crease_normals(vertices: np.ndarray, faces: np.ndarray, crease_deg: float = 50.0, max_valence: int = 64
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smooth normals that stay sharp across creases (like "auto smooth"), splitting vertices where needed.

    Vertices at the same position are welded first, so UV seams do not show up as shading seams. Each corner's normal is
    the area-weighted sum of the normals of the faces around its position that are within `crease_deg` of the corner's
    own face. Positions shared by > max_valence corners (fan centres) use the simpler rule: all-face average if within
    the crease angle of the corner's face, else the face normal.

    Returns (src [N] int64 index into vertices, normals [N,3] float32 unit, faces [F,3] int32 into the N new vertices).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    F = len(f)
    tri = v[f]
    fn_w = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 * area
    fn = fn_w / np.maximum(np.linalg.norm(fn_w, axis=1, keepdims=True), 1e-300)
    cos_t = np.cos(np.deg2rad(crease_deg))

    pid = weld_ids(v)
    cp = pid[f].reshape(-1)  # [3F] position id of every corner
    cf = np.repeat(np.arange(F), 3)  # [3F] face of every corner
    n_pos = int(cp.max()) + 1 if len(cp) else 0
    count = np.bincount(cp, minlength=n_pos)

    # Per-position sums. A position whose faces all lie within crease/2 of their mean normal is smooth (any two of its
    # faces are then within the crease angle): every corner there gets the full sum, no pair search needed.
    Nv = np.stack([np.bincount(cp, weights=np.repeat(fn_w[:, c], 3), minlength=n_pos) for c in range(3)], 1)
    Nv_hat = Nv / np.maximum(np.linalg.norm(Nv, axis=1, keepdims=True), 1e-300)
    corner_cos = (fn[cf] * Nv_hat[cp]).sum(1)
    pos_min = np.full(n_pos, 2.0)
    np.minimum.at(pos_min, cp, corner_cos)
    smooth = (pos_min >= np.cos(np.deg2rad(crease_deg) / 2))[cp]
    N = Nv[cp].copy()
    low = count[cp] <= max_valence
    # Creased, low-valence positions: pairs (corner a, corner b) sharing the position, b's face within the crease.
    sel = ~smooth & low
    order = np.argsort(cp, kind="stable")
    sorted_sel = order[sel[order]]
    if len(sorted_sel):
        starts_all = np.concatenate([[0], np.cumsum(count)[:-1]])  # start of each position's run in `order`
        pos_of = cp[sorted_sel]
        k = count[pos_of]
        P = int(k.sum())
        a = np.repeat(sorted_sel, k)
        rep_off = np.repeat(np.cumsum(k) - k, k)
        b = order[np.repeat(starts_all[pos_of], k) + (np.arange(P) - rep_off)]
        fb = cf[b]
        keep = (fn[cf[a]] * fn[fb]).sum(1) >= cos_t
        a, fb = a[keep], fb[keep]
        N[sorted_sel] = 0.0
        for c in range(3):
            N[:, c] += np.bincount(a, weights=fn_w[fb, c], minlength=3 * F)
    # Creased fan centres: the all-face average if within the crease angle of the corner's face, else flat.
    hi = np.nonzero(~smooth & ~low)[0]
    if len(hi):
        nv, nf = Nv_hat[cp[hi]], fn[cf[hi]]
        N[hi] = np.where(((nv * nf).sum(1) >= cos_t)[:, None], nv, nf)

    norm = np.linalg.norm(N, axis=1, keepdims=True)
    N = np.where(norm > 1e-300, N / np.maximum(norm, 1e-300), fn[cf])
    # Merge corners of the same vertex whose normals agree (all of them on smooth surfaces).
    q = np.round(N * 2047.0).astype(np.int64) + 2048  # 12 bits per component
    key = f.reshape(-1) * (1 << 36) + (q[:, 0] << 24) + (q[:, 1] << 12) + q[:, 2]
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    src = f.reshape(-1)[first]
    return src, N[first].astype(np.float32), inverse.reshape(F, 3).astype(np.int32)


def is_closed_outward(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """True if the mesh (vertices welded by position) is a closed, consistently oriented 2-manifold whose every
    connected component has positive signed volume, i.e. back faces can never be seen from outside it."""
    v = np.asarray(vertices, np.float64)
    pid = weld_ids(v)
    f = pid[np.asarray(faces, np.int64)]
    if len(f) == 0 or (f[:, 0] == f[:, 1]).any() or (f[:, 1] == f[:, 2]).any() or (f[:, 2] == f[:, 0]).any():
        return False
    n = int(pid.max()) + 1
    a = f.reshape(-1)
    b = f[:, [1, 2, 0]].reshape(-1)
    fwd = np.sort(a * n + b)
    if (fwd[1:] == fwd[:-1]).any():  # a directed edge used twice: inconsistent winding or non-manifold
        return False
    if not np.array_equal(fwd, np.sort(b * n + a)):  # a half-edge without its opposite: open boundary
        return False
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    n_comp, label = connected_components(m, directed=False)
    tri = v[np.asarray(faces, np.int64)]
    vol6 = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    comp_vol = np.bincount(label[f[:, 0]], weights=vol6, minlength=n_comp)
    return bool((comp_vol > 0).all())


# --------------------------------------------------------------------------------------------------------------------
# shaders

# Few varyings on purpose: llvmpipe sets up a plane equation per varying per triangle on one thread, which is the
# serial part of a CPU render. Object coordinates are recovered per fragment from the camera-space point (an affine
# map, exact up to float32) instead of being interpolated, and colour / uv share one attribute.
_VS = """
#version 330
uniform mat4 u_mv;    // object -> OpenCV camera, mm
uniform mat3 u_nmat;  // normal matrix of u_mv
uniform mat4 u_proj;  // OpenCV camera -> clip, see projection_from_K
in vec3 in_pos;
in vec3 in_nrm;
in vec3 in_attr;      // rgb albedo, or (u, v, 0) for textured meshes
out vec3 v_cam;
out vec3 v_nrm;
out vec3 v_attr;
void main() {
    vec4 pc = u_mv * vec4(in_pos, 1.0);
    v_cam = pc.xyz;
    v_nrm = u_nmat * in_nrm;
    v_attr = in_attr;
    gl_Position = u_proj * pc;
}
"""

_FS = """
#version 330
uniform sampler2D u_tex;
uniform bool u_use_tex;
uniform mat3 u_obj_R;       // object <- camera: x_obj = u_obj_R * x_cam + u_obj_t
uniform vec3 u_obj_t;
uniform vec3 u_light_dir;   // camera frame, towards the light
uniform vec3 u_light_col;
uniform float u_ambient;
uniform float u_diffuse;
uniform float u_specular;
uniform float u_shininess;
uniform float u_instance;   // written as instance + 1 so that the cleared value 0 means background
in vec3 v_cam;
in vec3 v_nrm;
in vec3 v_attr;
layout(location = 0) out vec4 f_rgb;
layout(location = 1) out vec4 f_xyz;
layout(location = 2) out float f_depth;
void main() {
    // Two-sided shading that survives inconsistent CAD winding: orient the geometric normal (from screen-space
    // derivatives of the camera-space position, exact for a planar triangle) towards the viewer, then the shading
    // normal to agree with it.
    vec3 view = -normalize(v_cam);
    vec3 n = normalize(v_nrm);
    vec3 ng = cross(dFdx(v_cam), dFdy(v_cam));
    if (dot(ng, ng) > 1e-30) {
        if (dot(ng, view) < 0.0) ng = -ng;
        if (dot(n, ng) < 0.0) n = -n;
    }
    vec3 albedo = u_use_tex ? texture(u_tex, v_attr.xy).rgb : v_attr;
    float lambert = max(dot(n, u_light_dir), 0.0);
    vec3 c = albedo * u_light_col * (u_ambient + u_diffuse * lambert);
    if (u_specular > 0.0 && lambert > 0.0) {
        c += u_specular * u_light_col * pow(max(dot(n, normalize(u_light_dir + view)), 0.0), u_shininess);
    }
    f_rgb = vec4(clamp(c, 0.0, 1.0), 1.0);
    f_xyz = vec4(u_obj_R * v_cam + u_obj_t, u_instance);
    f_depth = v_cam.z;
}
"""

_FS_DEPTH = """
#version 330
in vec3 v_cam;
layout(location = 0) out float f_depth;
void main() { f_depth = v_cam.z; }
"""


# --------------------------------------------------------------------------------------------------------------------
# renderer


@dataclass
class _GpuMesh:
    vbo: object
    ibo: object
    vao: object
    vao_depth: object
    texture: object | None
    cull: bool  # closed & outward-oriented: back faces can be culled
    center: np.ndarray  # [3] bbox centre, mm
    radius: float  # bounding radius about the centre, mm
    ref: weakref.ref

    def release(self) -> None:
        for o in (self.vao, self.vao_depth, self.vbo, self.ibo, self.texture):
            if o is not None:
                o.release()


def _as_poses(poses: np.ndarray) -> np.ndarray:
    T = np.asarray(poses, np.float64)
    if T.shape == (4, 4):
        T = T[None]
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"poses must be [B, 4, 4] (or [4, 4]) T_cam_from_obj, got {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError("poses contain NaN or inf")
    return T


def _as_Ks(K: np.ndarray, B: int) -> np.ndarray:
    K = np.asarray(K, np.float64)
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (B, 3, 3))
    if K.shape != (B, 3, 3):
        raise ValueError(f"K must be [3, 3] or [{B}, 3, 3], got {K.shape}")
    if not np.isfinite(K).all() or (K[:, 0, 0] <= 0).any() or (K[:, 1, 1] <= 0).any():
        raise ValueError("K must be finite with positive focal lengths")
    return K


class Renderer:
    """One headless GL context + framebuffers, reused across calls.

    backend: "egl" (default; Mesa llvmpipe on CPU, NVIDIA's EGL on a GPU) or anything moderngl/glcontext accepts
    ("x11", ...). device_index picks the EGL device on multi-GPU hosts.
    cull_back_faces: None = per mesh, only when it is closed and consistently outward-oriented (then culling cannot
    change the image for a camera outside the object and halves the raster work); True / False force it.
    anisotropy: texture anisotropic filtering; None = 8 on GPUs, 1 on software rasterisers (where it is costly).
    crease_deg: dihedral angle above which edges are shaded sharp (see crease_normals).
    chunk_bytes: framebuffer memory per batch chunk; views per chunk = min(this / per-view bytes, max size / height).
    """

    def __init__(self, width: int, height: int, backend: str | None = None, device_index: int = 0,
                 cull_back_faces: bool | None = None, anisotropy: float | None = None, crease_deg: float = 50.0,
                 chunk_bytes: int = 256 * 2**20, max_cached_meshes: int = 16) -> None:
        if int(width) < 1 or int(height) < 1:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        self.width, self.height = int(width), int(height)
        self.backend = backend or "egl"
        self.crease_deg = float(crease_deg)
        self.chunk_bytes = int(chunk_bytes)
        self.max_cached_meshes = int(max_cached_meshes)
        self.cull_back_faces = cull_back_faces
        try:
            import moderngl
        except ImportError as e:
            raise RendererError("moderngl is not installed (pip install moderngl)") from e
        self._mgl = moderngl
        kwargs = {"backend": self.backend}
        if self.backend == "egl":
            kwargs["device_index"] = int(device_index)
        try:
            self.ctx = moderngl.create_standalone_context(require=330, **kwargs)
        except Exception as e:
            raise RendererError(
                f"could not create a headless OpenGL 3.3 context with backend={self.backend!r}: {e}. "
                "For EGL install libegl1 and Mesa (apt-get install libegl1 libgl1-mesa-dri) for CPU rendering, or "
                "the NVIDIA driver's EGL (libEGL_nvidia + glvnd vendor file) on a GPU; a display-less machine cannot "
                "use backend='x11'."
            ) from e
        self.ctx.gc_mode = None  # we release explicitly
        self._closed = False
        self._meshes: OrderedDict[int, _GpuMesh] = OrderedDict()
        self._fbo = self._fbo_depth = None
        self._fbo_tiles = self._fbo_depth_tiles = 0
        self.gl_renderer = self.ctx.info.get("GL_RENDERER", "?")
        self.max_size = int(min(self.ctx.info.get("GL_MAX_RENDERBUFFER_SIZE", 4096),
                                *self.ctx.info.get("GL_MAX_VIEWPORT_DIMS", (16384, 16384))))
        self.max_texture_size = int(self.ctx.info.get("GL_MAX_TEXTURE_SIZE", 4096))
        self.software = any(k in self.gl_renderer.lower() for k in ("llvmpipe", "softpipe", "swrast", "lavapipe"))
        self.anisotropy = float(anisotropy if anisotropy is not None else (1.0 if self.software else 8.0))
        if self.width > self.max_size or self.height > self.max_size:
            self.close()
            raise RendererError(
                f"image {self.width}x{self.height} exceeds this GL's max framebuffer size {self.max_size}"
            )
        log.info("renderer: %s via %s", self.gl_renderer, self.backend)
        with self.ctx:
            self._prog = self.ctx.program(vertex_shader=_VS, fragment_shader=_FS)
            self._prog_depth = self.ctx.program(vertex_shader=_VS, fragment_shader=_FS_DEPTH)
            self._prog["u_tex"].value = 0

    # -- lifecycle --
    def close(self) -> None:
        if getattr(self, "_closed", True):
            return
        self._closed = True
        try:
            with self.ctx:
                for g in self._meshes.values():
                    g.release()
                self._meshes.clear()
                for fb in (self._fbo, self._fbo_depth):
                    if fb is not None:
                        _release_fbo(fb)
        finally:
            self.ctx.release()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # best effort; explicit close() is preferred
        try:
            self.close()
        except Exception:
            pass

    def forget(self, mesh: Mesh) -> None:
        """Drop the GPU copy of a mesh (after editing it in place, or to free memory)."""
        g = self._meshes.pop(id(mesh), None)
        if g is not None:
            with self.ctx:
                g.release()

    # -- resources --
    def _gpu_mesh(self, mesh: Mesh) -> _GpuMesh:
        if self._closed:
            raise RendererError("renderer is closed")
        # Purge entries whose Mesh died (ids get reused) and keep an LRU bound on GPU memory.
        for key in [k for k, g in self._meshes.items() if g.ref() is None]:
            self._meshes.pop(key).release()
        g = self._meshes.get(id(mesh))
        if g is not None and g.ref() is mesh:
            self._meshes.move_to_end(id(mesh))
            return g
        g = self._upload(mesh)
        self._meshes[id(mesh)] = g
        while len(self._meshes) > self.max_cached_meshes:
            self._meshes.popitem(last=False)[1].release()
        return g

    def _upload(self, mesh: Mesh) -> _GpuMesh:
        if mesh.num_faces == 0:
            raise ValueError(f"{mesh.name or 'mesh'}: no faces to render")
        src, normals, faces = crease_normals(mesh.vertices, mesh.faces, self.crease_deg)
        n = len(src)
        data = np.zeros((n, 9), np.float32)
        data[:, 0:3] = mesh.vertices[src]
        data[:, 3:6] = normals
        use_tex = mesh.is_textured
        if use_tex:
            data[:, 6:8] = mesh.uvs[src]
        else:
            data[:, 6:9] = mesh.albedo_vertex_colors()[src]
        ctx = self.ctx
        vbo = ctx.buffer(data.tobytes())
        ibo = ctx.buffer(np.ascontiguousarray(faces, np.int32).tobytes())
        vao = ctx.vertex_array(self._prog, [(vbo, "3f 3f 3f", "in_pos", "in_nrm", "in_attr")],
                               index_buffer=ibo, index_element_size=4)
        vao_depth = ctx.vertex_array(self._prog_depth, [(vbo, "3f 24x", "in_pos")], index_buffer=ibo,
                                     index_element_size=4)
        tex = None
        if use_tex:
            img = mesh.texture
            if max(img.shape[:2]) > self.max_texture_size:
                import cv2

                s = self.max_texture_size / max(img.shape[:2])
                img = cv2.resize(img, (max(1, int(img.shape[1] * s)), max(1, int(img.shape[0] * s))),
                                 interpolation=cv2.INTER_AREA)
            # GL's t = 0 is the first uploaded row; our UVs have v = 0 at the bottom of the image.
            tex = ctx.texture((img.shape[1], img.shape[0]), 3, np.ascontiguousarray(img[::-1]).tobytes(), alignment=1)
            tex.build_mipmaps()
            tex.filter = (self._mgl.LINEAR_MIPMAP_LINEAR, self._mgl.LINEAR)
            tex.anisotropy = self.anisotropy
        if self.cull_back_faces is None:
            cull = is_closed_outward(mesh.vertices, mesh.faces)
        else:
            cull = bool(self.cull_back_faces)
        return _GpuMesh(vbo, ibo, vao, vao_depth, tex, cull, mesh.bbox_center(), mesh.bounding_radius(),
                        weakref.ref(mesh))

    def _tiles_per_chunk(self, bytes_per_px: int) -> int:
        W, H = self.width, self.height
        by_size = max(1, self.max_size // H)
        by_mem = max(1, self.chunk_bytes // (W * H * bytes_per_px))
        return int(min(by_size, by_mem))

    def _color_fbo(self, tiles: int):
        if self._fbo is None or self._fbo_tiles < tiles:
            if self._fbo is not None:
                _release_fbo(self._fbo)
            size = (self.width, self.height * tiles)
            ctx = self.ctx
            self._fbo = ctx.framebuffer(
                color_attachments=[ctx.renderbuffer(size, 4, dtype="f1"), ctx.renderbuffer(size, 4, dtype="f4"),
                                   ctx.renderbuffer(size, 1, dtype="f4")],
                depth_attachment=ctx.depth_renderbuffer(size))
            self._fbo_tiles = tiles
        return self._fbo

    def _depth_fbo(self, tiles: int):
        if self._fbo_depth is None or self._fbo_depth_tiles < tiles:
            if self._fbo_depth is not None:
                _release_fbo(self._fbo_depth)
            size = (self.width, self.height * tiles)
            self._fbo_depth = self.ctx.framebuffer(color_attachments=[self.ctx.renderbuffer(size, 1, dtype="f4")],
                                                   depth_attachment=self.ctx.depth_renderbuffer(size))
            self._fbo_depth_tiles = tiles
        return self._fbo_depth

    # -- uniforms --
    @staticmethod
    def _write_pose(prog, T: np.ndarray, K: np.ndarray, W: int, H: int, near: float, far: float) -> None:
        prog["u_mv"].write(T.T.astype(np.float32).tobytes())  # GLSL matrices are column-major
        nmat = prog.get("u_nmat", None)
        if nmat is not None:
            nmat.write(np.linalg.inv(T[:3, :3]).astype(np.float32).tobytes())  # (R^-1)^T, column-major
        if prog.get("u_obj_R", None) is not None:
            Ti = np.linalg.inv(T)
            prog["u_obj_R"].write(Ti[:3, :3].T.astype(np.float32).tobytes())
            prog["u_obj_t"].write(Ti[:3, 3].astype(np.float32).tobytes())
        prog["u_proj"].write(projection_from_K(K, W, H, near, far).T.astype(np.float32).tobytes())

    def _set_light(self, light: Light | None) -> None:
        light = light or Light()
        p = self._prog
        p["u_light_dir"].value = tuple(float(x) for x in light.direction)
        p["u_light_col"].value = tuple(float(x) for x in light.colour)
        p["u_ambient"].value = float(light.ambient)
        p["u_diffuse"].value = float(light.diffuse)
        p["u_specular"].value = float(light.specular)
        p["u_shininess"].value = float(light.shininess)

    def _raster_state(self, g: _GpuMesh) -> None:
        # Front faces are clockwise in window space: we render with y not flipped (see module doc).
        self.ctx.enable_only(self._mgl.DEPTH_TEST | (self._mgl.CULL_FACE if g.cull else 0))
        self.ctx.depth_func = "<"
        self.ctx.front_face = "cw"
        self.ctx.cull_face = "back"

    def _bind_material(self, g: _GpuMesh) -> None:
        if g.texture is not None:
            g.texture.use(0)
        self._prog["u_use_tex"].value = g.texture is not None

    # -- public API --
    def render(self, mesh: Mesh, K: np.ndarray, poses: np.ndarray, light: Light | None = None,
               background: np.ndarray | None = None) -> RenderOutput:
        """Render one mesh at B poses.

        K: [3,3] or [B,3,3] float64; poses: [B,4,4] (or [4,4]) T_cam_from_obj in mm.
        background: None (black), an RGB triple, [H,W,3] or [B,H,W,3] uint8, composited where nothing was rendered.
        """
        T = _as_poses(poses)
        B = len(T)
        Ks = _as_Ks(K, B)
        W, H = self.width, self.height
        rgb = np.empty((B, H, W, 3), np.uint8)
        depth = np.empty((B, H, W), np.float32)
        xyz = np.empty((B, H, W, 3), np.float32)
        with self.ctx:
            g = self._gpu_mesh(mesh)
            z_c = T[:, 2, :3] @ g.center + T[:, 2, 3]
            tiles = min(B, self._tiles_per_chunk(4 + 16 + 4 + 4))
            fbo = self._color_fbo(tiles)
            self._set_light(light)
            self._bind_material(g)
            self._prog["u_instance"].value = 1.0
            self._raster_state(g)
            for s in range(0, B, tiles):
                n = min(tiles, B - s)
                fbo.use()
                fbo.scissor = None
                fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0, viewport=(0, 0, W, H * n))
                for k in range(n):
                    near, far = _near_far(z_c[s + k : s + k + 1], g.radius)
                    fbo.viewport = (0, H * k, W, H)
                    fbo.scissor = (0, H * k, W, H)
                    self._write_pose(self._prog, T[s + k], Ks[s + k], W, H, near, far)
                    g.vao.render(self._mgl.TRIANGLES)
                fbo.scissor = None
                vp = (0, 0, W, H * n)
                fbo.read_into(rgb, viewport=vp, components=3, attachment=0, alignment=1, dtype="f1",
                              write_offset=s * H * W * 3)
                fbo.read_into(xyz, viewport=vp, components=3, attachment=1, alignment=1, dtype="f4",
                              write_offset=s * H * W * 12)
                fbo.read_into(depth, viewport=vp, components=1, attachment=2, alignment=1, dtype="f4",
                              write_offset=s * H * W * 4)
        out = RenderOutput(rgb, depth, xyz)
        if background is not None:
            _composite(out.rgb, out.mask, background, (B, H, W))
        return out

    def render_depth(self, mesh: Mesh, K: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """Depth only ([B,H,W] float32 mm, 0 = none): cheaper, for VSD and visibility tests."""
        T = _as_poses(poses)
        B = len(T)
        Ks = _as_Ks(K, B)
        W, H = self.width, self.height
        depth = np.empty((B, H, W), np.float32)
        with self.ctx:
            g = self._gpu_mesh(mesh)
            z_c = T[:, 2, :3] @ g.center + T[:, 2, 3]
            tiles = min(B, self._tiles_per_chunk(4 + 4))
            fbo = self._depth_fbo(tiles)
            self._raster_state(g)
            for s in range(0, B, tiles):
                n = min(tiles, B - s)
                fbo.use()
                fbo.scissor = None
                fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0, viewport=(0, 0, W, H * n))
                for k in range(n):
                    near, far = _near_far(z_c[s + k : s + k + 1], g.radius)
                    fbo.viewport = (0, H * k, W, H)
                    fbo.scissor = (0, H * k, W, H)
                    self._write_pose(self._prog_depth, T[s + k], Ks[s + k], W, H, near, far)
                    g.vao_depth.render(self._mgl.TRIANGLES)
                fbo.scissor = None
                fbo.read_into(depth, viewport=(0, 0, W, H * n), components=1, attachment=0, alignment=1, dtype="f4",
                              write_offset=s * H * W * 4)
        return depth

    def render_scene(self, meshes: list[Mesh], poses: list[np.ndarray], K: np.ndarray, light: Light | None = None,
                     background: np.ndarray | None = None) -> SceneRenderOutput:
        """Several objects in one image with mutual occlusion; instance[v, u] = index of the visible object or -1."""
        if len(meshes) != len(poses):
            raise ValueError(f"render_scene: {len(meshes)} meshes but {len(poses)} poses")
        if not meshes:
            raise ValueError("render_scene: no meshes")
        if len(meshes) >= 2**24:
            raise ValueError("render_scene: too many objects")
        T = _as_poses(np.stack([np.asarray(p, np.float64) for p in poses]))
        K = _as_Ks(K, 1)[0]
        W, H = self.width, self.height
        rgb = np.empty((H, W, 3), np.uint8)
        depth = np.empty((H, W), np.float32)
        xyz4 = np.empty((H, W, 4), np.float32)
        with self.ctx:
            gs = [self._gpu_mesh(m) for m in meshes]
            z_c = np.array([t[2, :3] @ g.center + t[2, 3] for t, g in zip(T, gs)])
            near, far = _near_far(z_c, np.array([g.radius for g in gs]))
            fbo = self._color_fbo(1)
            self._set_light(light)
            fbo.use()
            fbo.scissor = None
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0, viewport=(0, 0, W, H))
            fbo.viewport = (0, 0, W, H)
            fbo.scissor = (0, 0, W, H)
            for i, (g, t) in enumerate(zip(gs, T)):
                self._raster_state(g)
                self._bind_material(g)
                self._prog["u_instance"].value = float(i + 1)
                self._write_pose(self._prog, t, K, W, H, near, far)
                g.vao.render(self._mgl.TRIANGLES)
            fbo.scissor = None
            vp = (0, 0, W, H)
            fbo.read_into(rgb, viewport=vp, components=3, attachment=0, alignment=1, dtype="f1")
            fbo.read_into(xyz4, viewport=vp, components=4, attachment=1, alignment=1, dtype="f4")
            fbo.read_into(depth, viewport=vp, components=1, attachment=2, alignment=1, dtype="f4")
        instance = np.rint(xyz4[..., 3]).astype(np.int32) - 1
        out = SceneRenderOutput(rgb, depth, instance, np.ascontiguousarray(xyz4[..., :3]))
        if background is not None:
            _composite(out.rgb[None], out.mask[None], background, (1, H, W))
        return out


def _release_fbo(fbo) -> None:
    for a in (*fbo.color_attachments, fbo.depth_attachment):
        if a is not None:
            a.release()
    fbo.release()


def _composite(rgb: np.ndarray, mask: np.ndarray, background, shape: tuple[int, int, int]) -> None:
    """In place: rgb [B,H,W,3] takes `background` where mask [B,H,W] is False."""
    B, H, W = shape
    bg = np.asarray(background)
    if bg.shape == (3,):
        bg = np.broadcast_to(np.clip(bg, 0, 255).astype(np.uint8), (B, H, W, 3))
    elif bg.shape == (H, W, 3):
        bg = np.broadcast_to(bg, (B, H, W, 3))
    elif bg.shape != (B, H, W, 3):
        raise ValueError(f"background must be an RGB triple, [{H},{W},3] or [{B},{H},{W},3]; got {bg.shape}")
    if bg.dtype != np.uint8:
        raise ValueError(f"background must be uint8, got {bg.dtype}")
    np.copyto(rgb, bg, where=~mask[..., None])
