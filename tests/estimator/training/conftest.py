"""Shared fixtures of the training tests: one torch thread, a tiny data folder (2 objects, 6 scenes at 112 px)."""

from pathlib import Path

import pytest
import torch

from opformer_mf.estimator.training.config import TrainConfig
from opformer_mf.estimator.training.data import DataConfig, generate

S = 112  # 8 x 8 patches


@pytest.fixture(autouse=True)
def one_thread(one_torch_thread):
    yield


@pytest.fixture(scope="session")
def data_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("train_data") / "tiny"
    cfg = DataConfig(size=S, template_level=0, crops_per_image=2, scene_width=320, scene_height=240, shard_images=3,
                     objects_per_image=(1, 2), seed=1)
    torch.set_num_threads(1)
    generate(root, 2, 6, cfg, workers=1, progress=False)
    return root


def _tiny_cfg(data: Path, out: Path, **kw) -> TrainConfig:
    base = dict(data=str(data), out=str(out), steps=4, batch=2, lr=1e-3, warmup=5, min_lr=1e-4, model_preset="tiny",
                templates_per_step=4, near_templates=4, augment=0.0, device="cpu", workers=0, val_every=0,
                ckpt_every=1000, log_every=5, progress=False)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture
def tiny_cfg():
    """TrainConfig factory of a tiny CPU run: tiny_cfg(data, out, **overrides)."""
    return _tiny_cfg
