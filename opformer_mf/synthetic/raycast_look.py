"""The look of the ray-cast test images (``synthetic.raycast_bop``): lights, materials, backgrounds and the camera
sensor, each drawn unlike the project's own generators so that a model is evaluated on data made another way.

- Lights: 1-3 point lights (a key light and dimmer fills) around the scene centre on the camera's side, warm to cool
  tints, a tinted ambient term and a random exposure (the project's renderer has one directional light).
- Materials: per object, matte (a quarter) or glossy (specular 0.1-0.9, shininess 8-300, log-uniform).
- Backgrounds: a smooth two- or three-colour gradient (linear or radial), or one of scikit-image's sample
  photographs (the same files ``synthetic.textures`` uses for training, but never as the square, rotated, flipped
  crops it takes): a quadrilateral of the photo warped by a homography onto the whole image (a plane seen at an
  angle), defocus-blurred (sigma 1.5-5 px) and shaded by a smooth illumination gradient. Without scikit-image only
  gradients are drawn.
- Sensor, applied to the whole image in this order: optical blur (Gaussian, sigma 0.3-0.8 px), Poisson-like shot
  noise (variance proportional to the signal) plus Gaussian read noise per channel, 8-bit quantisation, and a JPEG
  round trip at quality 70-95 (the images are then stored as PNG like every BOP rgb/ image).
"""

from __future__ import annotations

import numpy as np

from opformer_mf.synthetic.raycast import Lighting, Material, PointLight

__all__ = ["outside_background", "random_lighting", "random_material", "sensor"]


def random_lighting(rng: np.random.Generator, centre: np.ndarray) -> Lighting:
    """1-3 point lights around ``centre`` ([3] camera frame, mm): each 400-1500 mm from it, on the camera's side and
    mostly above (image up = -y); intensities are set at the centre (key 0.9-1.6, fills 0.15-0.6)."""
    centre = np.asarray(centre, np.float64)
    lights = []
    for k in range(int(rng.integers(1, 4))):
        d = np.array([rng.uniform(-1, 1), rng.uniform(-1.0, 0.3), -rng.uniform(0.2, 1.0)])
        d /= np.linalg.norm(d)
        dist = rng.uniform(400.0, 1500.0)
        pos = centre + dist * d
        tint = np.array([1.0, 0.92, 0.8]) if rng.random() < 0.5 else np.array([0.85, 0.93, 1.0])
        tint = 1.0 + rng.uniform(0.0, 1.0) * (tint - 1.0)
        level = rng.uniform(0.9, 1.6) if k == 0 else rng.uniform(0.15, 0.6)
        # Colour at ref_distance; the falloff (ref / r)^2 then delivers `level` at the centre.
        lights.append(PointLight(pos, level * tint * (dist / 1000.0) ** 2))
    ambient = rng.uniform(0.02, 0.2) * (1.0 + rng.uniform(-0.15, 0.15, 3))
    return Lighting(lights, ambient, ref_distance=1000.0, exposure=float(rng.uniform(0.8, 1.25)))


def random_material(rng: np.random.Generator) -> Material:
    if rng.random() < 0.25:
        return Material(specular=float(rng.uniform(0.0, 0.05)), shininess=float(rng.uniform(4.0, 16.0)))
    return Material(specular=float(rng.uniform(0.1, 0.9)), shininess=float(np.exp(rng.uniform(np.log(8), np.log(300)))))


def _colour(rng: np.random.Generator) -> np.ndarray:
    import cv2

    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(0, 200), rng.uniform(40, 250)]]], np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)


def _gradient_field(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """[H, W] float32 in [0, 1]: a linear ramp at a random angle or a radial one about a random point."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    xs, ys = xs / max(width, height), ys / max(width, height)
    if rng.random() < 0.5:
        a = rng.uniform(0, 2 * np.pi)
        g = xs * np.cos(a) + ys * np.sin(a)
    else:
        g = np.hypot(xs - rng.uniform(0, 1), ys - rng.uniform(0, 0.75))
    return (g - g.min()) / max(float(np.ptp(g)), 1e-6)


def _gradient(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    g = _gradient_field(rng, height, width)[..., None]
    a, b = _colour(rng), _colour(rng)
    img = a * (1 - g) + b * g
    if rng.random() < 0.4:  # a third colour towards one end
        g2 = _gradient_field(rng, height, width)[..., None] ** 2
        img = img * (1 - 0.6 * g2) + _colour(rng) * 0.6 * g2
    return img


def _warped_photo(rng: np.random.Generator, photo: np.ndarray, height: int, width: int) -> np.ndarray:
    import cv2

    h, w = photo.shape[:2]
    # A trapezoid-ish quadrilateral of the photo (narrower at the top: a plane receding from the camera).
    top = rng.uniform(0.05, 0.3)
    x0, x1 = rng.uniform(0, 0.15) * w, rng.uniform(0.85, 1.0) * w
    y0, y1 = rng.uniform(0, 0.25) * h, rng.uniform(0.75, 1.0) * h
    dx = top * (x1 - x0)
    src = np.float32([[x0 + dx, y0], [x1 - dx, y0], [x1, y1], [x0, y1]])
    src += rng.normal(0, 0.02 * min(w, h), src.shape).astype(np.float32)
    dst = np.float32([[0, 0], [width, 0], [width, height], [0, height]])
    M = cv2.getPerspectiveTransform(src, dst)
    img = cv2.warpPerspective(photo, M, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), float(rng.uniform(1.5, 5.0)))
    gain = 0.55 + 0.6 * _gradient_field(rng, height, width)[..., None]
    return img * gain * rng.uniform(0.85, 1.1, 3).astype(np.float32)


def outside_background(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """[H, W, 3] uint8: a warped, defocused sample photograph (65 %) or a smooth gradient (module docstring)."""
    from opformer_mf.synthetic.textures import photos

    lib = photos()
    if lib and rng.random() < 0.65:
        img = _warped_photo(rng, lib[int(rng.integers(len(lib)))], height, width)
    else:
        img = _gradient(rng, height, width)
    return np.clip(img, 0, 255).astype(np.uint8)


def sensor(rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
    """[H, W, 3] uint8 camera output of a float sRGB image in [0, 1]: blur, shot + read noise, 8 bits, JPEG 70-95."""
    import cv2

    img = cv2.GaussianBlur(np.asarray(image, np.float32), (0, 0), float(rng.uniform(0.3, 0.8)))
    shot, read = rng.uniform(2e-4, 2e-3), rng.uniform(0.002, 0.01)
    std = np.sqrt(shot * np.clip(img, 0, 1) + read**2)
    img = img + std * rng.standard_normal(img.shape).astype(np.float32)
    u8 = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", u8[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(70, 96))])
    if not ok:
        raise RuntimeError("sensor: OpenCV could not encode the JPEG")
    return np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
