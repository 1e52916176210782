"""Decoder latency against the foreground share of the template patches (issue 5), on CUDA.

The decoder runs on foreground template tokens only; the reference is the same layers over every template token
(background ones as queries, foreground ones as keys, the set expanded per image), which is what it did before.
Both give the same foreground descriptors (printed: max difference). d = 576 (the paper's), 42 templates of 30 x 30
patches, random tokens, bf16 autocast; the backbone plays no part.

    python benchmarks/bench_decoder.py [--instances 10] [--fractions 0.45 0.6 0.75]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch
import torch.nn.functional as F

from opformer_mf.estimator.backbone import vit_tiny_reg4
from opformer_mf.estimator.model import OPFormer, OPFormerConfig, TemplateEmbedding
from opformer_mf.estimator.rope import grid_positions, rope_table


def all_tokens_decode(m: OPFormer, tok: torch.Tensor, te: TemplateEmbedding, grid: tuple[int, int]) -> list:
    rope = rope_table(grid_positions(*grid, device=tok.device), m.freqs2d)
    x, t = tok, te.tokens.to(tok.dtype).expand(tok.shape[0], -1, -1)
    keys, outs = te.fg_index.to(tok.device), []
    for i, layer in enumerate(m.decoder, start=1):
        x, t = layer(x, t, rope, keys)
        if i in m.config.output_layers:
            outs.append((F.normalize(x.float(), dim=-1), F.normalize(t.float(), dim=-1)))
    return outs


def _ms(fn, repeats: int) -> float:
    for _ in range(3):
        fn()
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    torch.cuda.synchronize()
    return (time.perf_counter() - t0) / repeats * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--instances", type=int, default=10)
    ap.add_argument("--fractions", type=float, nargs="+", default=[0.45, 0.6, 0.75])
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args()
    dev = "cuda"
    m = OPFormer(OPFormerConfig(backbone=dataclasses.replace(vit_tiny_reg4(), depth=1))).to(dev).eval()
    M, B, grid = 42 * 900, args.instances, (30, 30)
    g = torch.Generator(device=dev).manual_seed(0)
    print(f"{torch.cuda.get_device_name()}: {B} instances, 42 templates x 900 patches, d = {m.config.dim}, bf16")
    for frac in args.fractions:
        fg = torch.rand(M, device=dev, generator=g) < frac
        te = TemplateEmbedding(torch.randn(1, M, m.config.dim, device=dev), torch.rand(M, 3, device=dev), fg, 42, grid)
        tok = torch.randn(B, grid[0] * grid[1], m.config.dim, device=dev)
        with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16):
            new = _ms(lambda: m.decode(tok, grid, te), args.repeats)
            old = _ms(lambda: all_tokens_decode(m, tok, te, grid), args.repeats)
            d1, d0 = m.decode(tok, grid, te), all_tokens_decode(m, tok, te, grid)
            err = max(float((d1.image[:, -1] - d0[-1][0]).abs().max()),
                      float((d1.templates[:, -1] - d0[-1][1][:, fg]).abs().max()))  # fmt: skip
        print(f"foreground {frac:.2f}: all tokens {old:.1f} ms, foreground only {new:.1f} ms, max |diff| {err:.1e}")


if __name__ == "__main__":
    main()
