"""End to end, on the CPU: 32 posed masked views (64 px) of a textured object -> NeRF -> held-out views.

Views come from the CAD renderer (``opformer_mf.templates``) with a light fixed to the object, so appearance is
view-consistent as on a turntable; where no GL context can be made, from the analytic ray-traced ellipsoid.
Held-out quality: PSNR over the union of the true and predicted masks (black background, as GPU.md measures the
peer), depth MAE over pixels in both masks, and the object frame recovered from the density alone.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from nerf_synthetic import fibonacci_dirs
from opformer_mf.geometry import look_at, make_K
from opformer_mf.nerf import NerfConfig, train_nerf
from opformer_mf.nocs import object_frame_from_points

SIZE = 64
DIAMETER = 100.0


def e2e_config(**kw) -> NerfConfig:
    # The "tiny" preset is the CPU budget this test tunes: ~4k samples per step, a 6-level grid (the object is ~35 px
    # across), 128 marching steps, 400 steps, distortion loss for a compact surface.
    return NerfConfig.preset("tiny", device="cpu", **kw)


def render_views(n: int, offset: float, seed: int):
    try:
        from opformer_mf.synthetic.procedural import make_textured_object
        from opformer_mf.templates.renderer import Light, Renderer

        renderer = Renderer(SIZE, SIZE)
    except Exception as e:  # no GL context here: fall back to the analytic scene
        from nerf_synthetic import RADII, make_views

        v = make_views(n, SIZE, offset=offset, seed=seed)
        v.diameter = 2 * float(RADII.max())
        v.frame = None
        v.why = f"analytic ellipsoid ({type(e).__name__}: {e})"
        return v
    mesh = make_textured_object(3, kind="blob", size_mm=DIAMETER)
    frame = object_frame_from_points(mesh.vertices)
    rng = np.random.default_rng(seed)
    K = make_K(SIZE * 1.4, SIZE * 1.4, (SIZE - 1) / 2, (SIZE - 1) / 2)
    light_obj = np.array([0.3, -0.5, 0.8])  # towards the light, object frame
    imgs, masks, depths, Ts = [], [], [], []
    for dv in fibonacci_dirs(n, offset):
        T = look_at(frame.center + dv * 2.6 * DIAMETER, frame.center + rng.normal(0, 3.0, 3))
        light = Light(direction=T[:3, :3] @ light_obj, ambient=0.45, diffuse=0.55)
        out = renderer.render(mesh, K, T[None], light=light, background=rng.integers(0, 256, 3).astype(np.uint8))
        imgs.append(out.rgb[0])
        masks.append(out.mask[0])
        depths.append(out.depth[0])
        Ts.append(T)
    renderer.close()
    return SimpleNamespace(
        images=np.stack(imgs), masks=np.stack(masks), K=np.repeat(K[None], n, 0), T_cam_from_obj=np.stack(Ts),
        depth=np.stack(depths), names=[f"render/{i:03d}" for i in range(n)], diameter=DIAMETER, frame=frame,
        why="CAD renderer",
    )  # fmt: skip


def heldout_metrics(model, test) -> tuple[float, float]:
    psnrs, maes = [], []
    for i in range(len(test.images)):
        out = model.render(test.K[i], test.T_cam_from_obj[i], SIZE, SIZE)
        gt = np.where(test.masks[i][..., None], test.images[i], 0).astype(np.float64) / 255
        pred = out["rgb"].astype(np.float64) / 255
        union = test.masks[i] | out["mask"]
        psnrs.append(-10 * np.log10(((pred - gt) ** 2)[union].mean()))
        both = test.masks[i] & out["mask"]
        maes.append(np.abs(out["depth"][both] - test.depth[i][both]).mean())
    return float(np.mean(psnrs)), float(np.mean(maes))


def test_onboarding_end_to_end(tmp_path):
    train = render_views(32, 0.0, seed=0)
    test = render_views(8, 0.37, seed=1)
    model = train_nerf(train, e2e_config(), out_dir=tmp_path / "nerf", progress=False)
    psnr, mae = heldout_metrics(model, test)
    print(f"e2e ({train.why}): held-out PSNR {psnr:.2f} dB, depth MAE {mae:.2f} mm ({100 * mae / train.diameter:.1f}%)")
    assert psnr > 20.0, (psnr, train.why)
    assert mae < 0.05 * train.diameter, (mae, train.why)
    if train.frame is not None:  # NOCS without CAD: the frame from the density is close to the mesh's
        f = model.estimate_object_frame()
        assert np.linalg.norm(f.center - train.frame.center) < 0.05 * train.diameter
        assert abs(f.radius - train.frame.radius) < 0.1 * train.frame.radius
