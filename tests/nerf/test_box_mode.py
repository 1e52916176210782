"""train_nerf(box=...): frame and hull from a box, empty outside it; unmasked views refused."""

from __future__ import annotations

import copy
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from nerf_synthetic import CENTER, RADII, make_views
from opformer_mf.nerf import NerfConfig, ViewsError, train_nerf, validate_views
from opformer_mf.nerf.model import NerfModel
from opformer_mf.nerf.trainer import box_frame_and_hull
from opformer_mf.posed_views import PosedViews, PosedViewsError


@pytest.fixture(scope="module")
def views():
    return make_views(12, 32)


def micro_config(**kw) -> NerfConfig:
    base = dict(
        steps=8, n_levels=4, log2_hashmap_size=10, base_resolution=4, max_resolution=32.0, hidden_dim=16,
        occ_resolution=16, render_steps=64, target_samples=2048, init_rays=256, min_rays=64, max_rays=512,
        occ_update_every=2, occ_warmup_steps=4, lr_warmup_steps=0, lr_final_factor=1.0, checkpoint_every=4,
        log_every=2, frame_resolution=16, device="cpu", min_steps=0,
    )  # fmt: skip
    base.update(kw)
    return NerfConfig.preset("tiny", **base)


BOX = np.stack([CENTER - 1.2 * RADII, CENTER + 1.2 * RADII])


def _unmasked(views):
    v = SimpleNamespace(**{k: copy.deepcopy(getattr(views, k))
                           for k in ("images", "masks", "K", "T_cam_from_obj", "names")})  # fmt: skip
    v.masks = np.ones_like(v.masks)
    return v


def test_errors_are_one_class():
    assert ViewsError is PosedViewsError


def test_duck_typed_views_are_checked_by_posed_views(views):
    validate_views(views)
    pv = PosedViews(images=views.images, masks=views.masks, K=views.K, T_cam_from_obj=views.T_cam_from_obj,
                    names=list(views.names))  # fmt: skip
    pv.validate()
    bad = PosedViews(images=views.images, masks=views.masks.astype(np.uint8), K=views.K,
                     T_cam_from_obj=views.T_cam_from_obj, names=list(views.names))  # fmt: skip
    with pytest.raises(PosedViewsError, match="mask must be bool"):
        bad.validate()
    with pytest.raises(PosedViewsError, match="at least 2 views"):
        validate_views(pv.subset([0]))
    # Unmasked views pass only with the mask contents unchecked.
    full = _unmasked(views)
    with pytest.raises(PosedViewsError, match="mask covers 100"):
        validate_views(full)
    validate_views(full, check_masks=False)


def test_box_frame_and_hull():
    frame, hull = box_frame_and_hull(BOX, 16, torch.device("cpu"))
    np.testing.assert_allclose(frame.center, CENTER)
    assert frame.radius == pytest.approx(1.2 * RADII.max())
    h = hull.numpy()
    assert h[:, 0, :].sum() == 0 and h[:, :, 0].sum() == 0  # the box is thinner than [-1, 1] along y and z
    assert h[:, 8, 8].all() and h.mean() < 0.75


def test_box_mode_with_masks_is_empty_outside_the_box(views, tmp_path):
    model = train_nerf(views, micro_config(), out_dir=tmp_path / "run", progress=False, box=BOX)
    np.testing.assert_allclose(model.box, BOX)
    x_out = torch.tensor([[0.0, 0.99, 0.0], [0.0, 0.0, -0.99]])  # inside [-1, 1]^3, outside the box
    assert (model.field.density(x_out) == 0).all()
    assert (model.field.density(torch.zeros(1, 3)) > 0).all()
    loaded = NerfModel.load(tmp_path / "run" / "nerf.pt", device="cpu")
    np.testing.assert_allclose(loaded.box, BOX)
    assert (loaded.field.density(x_out) == 0).all()


def test_unmasked_views_are_refused_before_work(views, tmp_path):
    out = tmp_path / "run"
    with pytest.raises(NotImplementedError, match="no masks"):
        train_nerf(_unmasked(views), micro_config(), out_dir=out, progress=False, box=BOX)
    assert not out.exists()
    with pytest.raises(ValueError, match="box must be"):
        train_nerf(views, micro_config(), progress=False, box=np.zeros((2, 3)))


def test_old_configs_with_the_removed_background_fields_load():
    d = micro_config().to_dict()
    d.update(bg_n_levels=4, bg_samples=8)  # what checkpoints of the removed unmasked prototype carry
    assert NerfConfig.from_dict(d).steps == 8
    with pytest.raises(ValueError, match="unknown fields"):
        NerfConfig.from_dict({**d, "no_such_field": 1})
