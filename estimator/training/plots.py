"""Training curves as a PNG (matplotlib, headless Agg backend): loss on a log axis and validation metrics."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from opformer_mf.files import atomic_write_bytes

__all__ = ["VALIDATION_KEYS", "draw_plot"]

# Validation keys drawn in the lower panel (val/: in-family unseen objects; heldout/: the held-out shape family).
VALIDATION_KEYS = ("val/match_acc", "val/ar", "heldout/match_acc", "heldout/ar", "bop/ar", "bop_heldout/ar")


def _ema(y: np.ndarray) -> np.ndarray:
    """Exponential moving average with a span of about a tenth of the points (NaN-tolerant)."""
    out, acc = np.empty_like(y), None
    alpha = 2.0 / (max(1, len(y) // 10) + 1)
    for i, v in enumerate(y):
        acc = v if acc is None or not np.isfinite(acc) else (1 - alpha) * acc + alpha * v
        out[i] = acc
    return out


def _series(rows: Sequence[dict[str, Any]], key: str) -> tuple[np.ndarray, np.ndarray]:
    pts = [(r["step"], r[key]) for r in rows if key in r and r[key] is not None]
    x = np.array([p[0] for p in pts], np.float64)
    y = np.array([p[1] for p in pts], np.float64)
    ok = np.isfinite(y)
    return x[ok], y[ok]


def draw_plot(path: str | os.PathLike, history: Sequence[dict[str, Any]], title: str = "") -> np.ndarray:
    """Loss (log axis: raw and EMA) and validation metrics (0..1) against step -> PNG written atomically.

    history: metrics-log rows (``step`` plus ``loss`` / ``val/...`` keys). Returns the RGB image [H, W, 3] uint8.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train = [r for r in history if "loss" in r]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9.6, 6.4), dpi=100, sharex=True)
    try:
        x, y = _series(train, "loss")
        y_pos = y > 0
        if y_pos.any():
            ax1.plot(x[y_pos], y[y_pos], lw=0.8, alpha=0.5, label="loss")
            ax1.plot(x[y_pos], _ema(y[y_pos]), lw=2, label="loss (EMA)")
            ax1.set_yscale("log")
            ax1.legend(loc="upper right")
        else:
            ax1.text(0.5, 0.5, "no data yet", ha="center", va="center", transform=ax1.transAxes)
        ax1.set_title(f"training loss {title}".strip())
        ax1.set_ylabel("loss")
        ax1.grid(True, alpha=0.3)
        drawn = 0
        for key in ("acc_i2t",) + VALIDATION_KEYS:
            xs, ys = _series(train if key == "acc_i2t" else history, key)
            if len(xs):
                ax2.plot(xs, ys, marker="o" if len(xs) <= 60 else None, ms=3,
                         label="train acc_i2t" if key == "acc_i2t" else key)  # fmt: skip
                drawn += 1
        if drawn:
            ax2.legend(loc="upper left", fontsize=8, ncol=2)
        else:
            ax2.text(0.5, 0.5, "no data yet", ha="center", va="center", transform=ax2.transAxes)
        ax2.set_ylim(0.0, 1.0)
        ax2.set_title("accuracy: training, and validation on unseen objects (val/) and the held-out family")
        ax2.set_xlabel("step")
        ax2.grid(True, alpha=0.3)
        fig.tight_layout()
        fig.canvas.draw()
        img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        import io

        buf = io.BytesIO()
        fig.savefig(buf, format="png")
    finally:
        plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())
    return img
