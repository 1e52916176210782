"""Frame extraction and selection: motion-spread, sharp, distinct frames; clear errors on unusable input.

Frames here are crops of one large random texture moving under a virtual camera (no rendering needed), so the image
motion of every frame is known exactly.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from opformer_mf.capture.frames import (  # noqa: E402
    CaptureInputError,
    FrameSelectionConfig,
    image_motion,
    list_images,
    select_frames,
    sharpness,
    write_frames,
)
from opformer_mf.files import write_png  # noqa: E402

W, H = 160, 120


@functools.lru_cache(maxsize=2)
def _texture(seed: int = 0, size: int = 800) -> np.ndarray:
    rng = np.random.default_rng(seed)
    acc = np.zeros((size, size, 3), np.float32)
    amp = 50.0
    for o in range(8):  # detail down to ~2 px, so blur is measurable
        g = 4 * 2**o
        acc += amp * cv2.resize(rng.normal(0, 1, (g, g, 3)).astype(np.float32), (size, size),
                                interpolation=cv2.INTER_CUBIC)
        amp *= 0.85
    return np.clip(acc + 128, 0, 255).astype(np.uint8)


def _crops(offsets: list[tuple[float, float]], seed: int = 0) -> list[np.ndarray]:
    tex = _texture(seed)
    out = []
    for x, y in offsets:
        M = np.float32([[1, 0, -x], [0, 1, -y]])
        out.append(cv2.warpAffine(tex, M, (W, H), flags=cv2.INTER_LINEAR))
    return out


def _folder(tmp_path, frames: list[np.ndarray], name: str = "frames"):
    d = tmp_path / name
    for i, f in enumerate(frames):
        write_png(d / f"frame{i}.png", f)
    return d


def _path(n: int, step: float, start=(100.0, 100.0)) -> list[tuple[float, float]]:
    return [(start[0] + i * step, start[1] + 0.3 * i * step) for i in range(n)]


def test_measures():
    a, b = _crops([(100, 100), (104, 100)])
    assert image_motion(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), cv2.cvtColor(b, cv2.COLOR_RGB2GRAY)) == pytest.approx(
        4 / np.hypot(W, H), rel=0.1)
    g = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY)
    assert sharpness(cv2.GaussianBlur(g, (0, 0), 2.0)) < 0.5 * sharpness(g)


def test_natural_order_and_write(tmp_path):
    frames = _crops(_path(12, 5))
    d = _folder(tmp_path, frames)
    names = [p.name for p in list_images(d)]
    assert names[:3] == ["frame0.png", "frame1.png", "frame2.png"] and names[-1] == "frame11.png"
    sel = select_frames(d, FrameSelectionConfig(min_frames=5))
    assert len(sel) == 12 and sel.names[10].endswith("frame10.png")
    files = write_frames(sel, tmp_path / "out")
    assert files[0] == "000000.png" and (tmp_path / "out" / files[-1]).is_file()


def test_selection_follows_motion_not_time(tmp_path):
    # Moves 6 px/frame, stops for 40 frames, moves again: the stop must not eat the budget.
    moving1 = _path(30, 6)
    stop = [moving1[-1]] * 40
    moving2 = _path(30, 6, start=(moving1[-1][0] + 6, moving1[-1][1] + 1.8))
    frames = _crops(moving1 + stop + moving2)
    sel = select_frames(_folder(tmp_path, frames), FrameSelectionConfig(target_count=30, min_frames=10))
    idx = sel.source_index
    assert 20 <= len(sel) <= 30
    in_stop = ((idx >= 30) & (idx < 70)).sum()
    assert in_stop <= 2, idx
    # roughly even spread along the path: no gap between chosen frames of more than 3 bins' worth of motion
    moving_pos = np.where(idx < 30, idx, np.where(idx >= 70, idx - 40, 30))
    assert np.diff(np.sort(moving_pos)).max() <= 6


def test_sharpest_frame_of_each_bin(tmp_path):
    frames = _crops(_path(60, 3))
    blurred = set(range(1, 60, 2))
    frames = [cv2.GaussianBlur(f, (0, 0), 2.5) if i in blurred else f for i, f in enumerate(frames)]
    sel = select_frames(_folder(tmp_path, frames), FrameSelectionConfig(target_count=30, min_frames=10))
    sharp_picked = np.mean([int(i) not in blurred for i in sel.source_index])
    assert sharp_picked >= 0.85, sel.source_index


def test_black_frames_dropped(tmp_path):
    frames = _crops(_path(20, 5))
    for i in (0, 1, 7):
        frames[i] = np.zeros_like(frames[i])
    sel = select_frames(_folder(tmp_path, frames), FrameSelectionConfig(min_frames=10))
    assert sel.n_black == 3 and not set(sel.source_index.tolist()) & {0, 1, 7}
    assert all(f.mean() > 20 for f in sel.images)


def test_all_black_is_an_error(tmp_path):
    d = _folder(tmp_path, [np.zeros((H, W, 3), np.uint8)] * 15)
    with pytest.raises(CaptureInputError, match="black"):
        select_frames(d)


def test_static_camera_is_an_error(tmp_path):
    rng = np.random.default_rng(1)
    base = _crops([(200, 200)])[0]
    frames = [np.clip(base + rng.normal(0, 2, base.shape), 0, 255).astype(np.uint8) for _ in range(30)]  # sensor noise
    with pytest.raises(CaptureInputError, match="hardly moves"):
        select_frames(_folder(tmp_path, frames))


def test_shaking_without_moving_is_an_error(tmp_path):
    rng = np.random.default_rng(2)
    offsets = [(200 + rng.uniform(-1.5, 1.5), 200 + rng.uniform(-1.5, 1.5)) for _ in range(60)]
    with pytest.raises(CaptureInputError, match="distinct views|hardly moves"):
        select_frames(_folder(tmp_path, _crops(offsets)), FrameSelectionConfig(target_count=40))


def test_too_few_frames_is_an_error(tmp_path):
    with pytest.raises(CaptureInputError, match="at least 10"):
        select_frames(_folder(tmp_path, _crops(_path(5, 20))))


def test_bad_paths(tmp_path):
    with pytest.raises(FileNotFoundError):
        select_frames(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CaptureInputError, match="no images"):
        select_frames(tmp_path / "empty")
    one = tmp_path / "one.png"
    write_png(one, _crops([(0, 0)])[0])
    with pytest.raises(CaptureInputError, match="single image"):
        select_frames(one)
    frames = _crops(_path(12, 5))
    frames[5] = cv2.resize(frames[5], (W // 2, H // 2))
    with pytest.raises(CaptureInputError, match="frame5.png.*80x60"):
        select_frames(_folder(tmp_path, frames, "mixed"))
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"not a video at all")
    with pytest.raises(CaptureInputError):
        select_frames(bad)


def test_video_input(tmp_path):
    from opformer_mf.synthetic.orbit import video_writer

    path = tmp_path / "clip.mp4"
    w = video_writer(path, 10, (W, H))
    if w is None:
        pytest.skip("no video writer (OpenCV without FFmpeg)")
    frames = _crops(_path(40, 4))
    for f in frames:
        w.write(np.ascontiguousarray(f[..., ::-1]))
    w.release()
    sel = select_frames(path, FrameSelectionConfig(target_count=20, min_frames=10, max_side=100))
    assert 15 <= len(sel) <= 20
    assert sel.n_input == 40 and sel.names[0].startswith(f"{path}#frame=")
    assert sel.images.shape[1:] == (75, 100, 3) and sel.scale == pytest.approx(100 / W)
    # decoded content matches what was written (lossy codec: loose)
    i = int(sel.source_index[3])
    small = cv2.resize(frames[i], (100, 75), interpolation=cv2.INTER_AREA)
    assert np.abs(sel.images[3].astype(float) - small).mean() < 12
