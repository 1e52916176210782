"""The shipped model file: its bytes (SHA-256) and its descriptors on a fixed input (a projection checksum, within
float noise), so a corrupted or swapped ``estimator/weights/opformer_small.safetensors`` fails here."""

import hashlib
from pathlib import Path

import numpy as np
import pytest
import torch

from opformer_mf.estimator.checkpoint import load_model

WEIGHTS = Path(__file__).resolve().parents[2] / "estimator" / "weights" / "opformer_small.safetensors"
SHA256 = "07b9bb4b32326ce0c5fecfa2892390846fa178051aea6097c439c2aa650f7001"
# Projections of the image / template descriptors of every output layer onto fixed random directions (see _checksum).
CHECKSUM = [7.855151, -14.043211, -11.366276, 8.377424, 32.393805, -3.288536]


def _fixed_input(size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A smooth random crop and 2 templates (RGB, NOCS, disc masks), the same on every machine."""
    g = torch.Generator().manual_seed(1234)
    low = torch.rand(3, 3, 8, 8, generator=g)
    imgs = torch.nn.functional.interpolate(low, size=(size, size), mode="bilinear", align_corners=False)
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, size), torch.linspace(-1, 1, size), indexing="ij")
    mask = (xx**2 + yy**2 < 0.6).expand(2, size, size)
    nocs = torch.stack([0.5 + 0.5 * xx, 0.5 + 0.5 * yy, 0.5 + 0.5 * torch.sqrt((1 - xx**2 - yy**2).clamp(min=0))])
    return imgs[:1], imgs[1:], nocs.expand(2, 3, size, size) * mask[:, None], mask


def _checksum(model) -> list[float]:
    crop, trgb, tnocs, tmask = _fixed_input(model.config.image_size)
    with torch.no_grad():
        emb = model.encode_templates(trgb, tnocs, tmask)
        d = model(crop, emb)
    g = torch.Generator().manual_seed(99)
    out = []
    for x in (d.image[0], d.templates[0]):  # [L, P, dim] each
        w = torch.randn(x.shape, generator=g, dtype=torch.float64)
        out += (x.double() * w).sum(dim=(1, 2)).tolist()
    return out


def test_shipped_file_is_the_recorded_one():
    if not WEIGHTS.is_file():
        pytest.skip("no shipped weights in this checkout")
    assert hashlib.sha256(WEIGHTS.read_bytes()).hexdigest() == SHA256


def test_shipped_descriptors_match_the_recorded_checksum():
    if not WEIGHTS.is_file():
        pytest.skip("no shipped weights in this checkout")
    torch.set_num_threads(1)
    model, _ = load_model(WEIGHTS)
    got = np.array(_checksum(model.float().eval()))
    assert got.shape == (len(CHECKSUM),)
    np.testing.assert_allclose(got, CHECKSUM, rtol=1e-3, atol=1e-3)
    # The checksum sees a weight change: one perturbed layer moves it far beyond the tolerance.
    with torch.no_grad():
        next(p for n, p in model.named_parameters() if n.startswith("decoder.")).add_(0.05)
    assert np.abs(np.array(_checksum(model)) - CHECKSUM).max() > 1e-2
