"""A procedural stereo generator with exact ground truth, in the spirit of FlyingThings3D.

Scene: a slanted background plane and 5-30 planar foreground surfaces (convex polygons, ellipses,
thin bars), each at its own depth and slant, textured with multi-scale noise, stripes, checkers,
flat colour (textureless and repetitive cases on purpose) or natural-image patches from the
images bundled in scikit-image (offline; used when it is installed).

Rendering is exact ray casting for planar surfaces in a rectified pair: a plane's disparity is an
affine function of left-image coordinates, d(x, y) = a x + b y + c. A left pixel sees the nearest
surface (largest d) containing it. A right pixel (x_r, y) meets surface s where x - d_s(x, y) =
x_r, i.e. at x = (x_r + b y + c) / (1 - a), so both views, their disparities and the occlusions
come from the same 3D surfaces, with subpixel precision. Textures are attached to the surface
(indexed by the left-view coordinates of the surface point), so both views see the same paint.

Output (GeneratedPair): left, right uint8 (H, W, 3) RGB; disparity_left, disparity_right float32
pixels (x_right = x_left - d for the left one, x_left = x_right + d for the right one);
occlusion_left bool (True where the left pixel is not visible in the right view).
Deterministic by seed. Photometric differences between the views (gain, gamma, noise, blur) are
applied by ``photometric_augment``.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np


@dataclasses.dataclass
class GeneratedPair:
    left: np.ndarray
    right: np.ndarray
    disparity_left: np.ndarray
    disparity_right: np.ndarray
    occlusion_left: np.ndarray


TEXTURE_KINDS = ("noise", "smooth", "stripes", "checkers", "flat", "natural")


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """height, width: image size; max_disparity: largest foreground disparity in pixels;
    surfaces: inclusive range of foreground surface counts; texture_kinds: drawn uniformly
    ("smooth", low-frequency noise only, makes resampling error negligible for geometry checks)."""

    height: int = 160
    width: int = 320
    max_disparity: float = 96.0
    min_surfaces: int = 5
    max_surfaces: int = 30
    texture_kinds: tuple = ("noise", "noise", "stripes", "checkers", "flat", "natural", "natural")


@dataclasses.dataclass
class _Surface:
    a: float  # disparity = a x + b y + c, in left-view coordinates
    b: float
    c: float
    shape: str
    params: tuple
    texture: np.ndarray  # (H, W + margin, 3) float32 0..1 painted in left-view coordinates
    texture_offset: float  # texture x coordinate of left-view x = 0 (surfaces extend beyond the frame)

    def disparity(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self.a * x + self.b * y + self.c

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if self.shape == "everywhere":
            return np.ones(np.broadcast(x, y).shape, dtype=bool)
        if self.shape == "ellipse":
            cx, cy, rx, ry, angle = self.params
            cos, sin = np.cos(angle), np.sin(angle)
            u = (x - cx) * cos + (y - cy) * sin
            v = -(x - cx) * sin + (y - cy) * cos
            return (u / rx) ** 2 + (v / ry) ** 2 <= 1.0
        # Convex polygon: inside every edge's half plane (vertices counter-clockwise).
        vertices = self.params[0]
        inside = np.ones(np.broadcast(x, y).shape, dtype=bool)
        for (x0, y0), (x1, y1) in zip(vertices, np.roll(vertices, -1, axis=0)):
            inside &= (x1 - x0) * (y - y0) - (y1 - y0) * (x - x0) >= 0
        return inside


@functools.lru_cache(maxsize=1)
def _natural_images() -> tuple[np.ndarray, ...]:
    """Images bundled inside the scikit-image wheel (no download), as float RGB 0..1."""
    try:
        from skimage import data
    except ImportError:
        return ()
    images = []
    for name in ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry", "hubble_deep_field",
                 "camera", "brick", "grass", "gravel", "coins", "moon", "page", "text", "horse", "colorwheel"):
        try:
            image = np.asarray(getattr(data, name)())
        except Exception:  # an image that would need a download: skip it
            continue
        if image.ndim == 2:
            image = np.repeat(image[..., None], 3, axis=2)
        image = image[..., :3].astype(np.float32)
        images.append(image / 255.0 if image.max() > 1.0 else image)
    return tuple(images)


def _texture(rng: np.random.Generator, height: int, width: int, kinds: tuple) -> np.ndarray:
    """One (height, width, 3) float32 texture in 0..1 of a kind drawn from ``kinds``."""
    kind = kinds[rng.integers(len(kinds))]
    naturals = _natural_images()
    if kind == "natural" and not naturals:
        kind = "noise"
    if kind in ("noise", "smooth"):
        texture = np.zeros((height, width, 3), np.float32)
        scales = [1, 2, 4, 8, 16, 32] if kind == "noise" else [16, 32, 64]
        for scale in rng.choice(scales, size=rng.integers(2, min(5, len(scales) + 1)), replace=False):
            small = rng.random((max(2, height // scale), max(2, width // scale), 3), dtype=np.float32)
            texture += cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC) * rng.uniform(0.3, 1.0)
        texture -= texture.min()
        texture /= max(float(texture.max()), 1e-6)
    elif kind == "stripes":
        period = rng.uniform(3.0, 24.0)
        angle = rng.uniform(0, np.pi)
        yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
        wave = 0.5 + 0.5 * np.sin(2 * np.pi * (xx * np.cos(angle) + yy * np.sin(angle)) / period)
        colours = rng.random((2, 3), dtype=np.float32)
        texture = colours[0] * wave[..., None] + colours[1] * (1 - wave[..., None])
    elif kind == "checkers":
        size = int(rng.integers(3, 20))
        yy, xx = np.mgrid[0:height, 0:width]
        board = ((xx // size + yy // size) % 2).astype(np.float32)
        colours = rng.random((2, 3), dtype=np.float32)
        texture = colours[0] * board[..., None] + colours[1] * (1 - board[..., None])
    elif kind == "flat":
        texture = np.broadcast_to(rng.random(3, dtype=np.float32), (height, width, 3)).copy()
        texture += rng.normal(0, 0.01, texture.shape).astype(np.float32)  # almost textureless
    else:
        image = naturals[rng.integers(len(naturals))]
        scale = rng.uniform(0.5, 1.5)
        resized = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        reps = (int(np.ceil(height / resized.shape[0])) + 1, int(np.ceil(width / resized.shape[1])) + 1, 1)
        tiled = np.tile(resized, reps)
        y0 = rng.integers(0, tiled.shape[0] - height + 1)
        x0 = rng.integers(0, tiled.shape[1] - width + 1)
        texture = tiled[y0:y0 + height, x0:x0 + width]
    return np.ascontiguousarray(np.clip(texture, 0, 1), dtype=np.float32)


def _shape(rng: np.random.Generator, height: int, width: int) -> tuple[str, tuple]:
    cx, cy = rng.uniform(-0.1 * width, 1.1 * width), rng.uniform(-0.1 * height, 1.1 * height)
    size = rng.uniform(0.05, 0.35) * min(height, width)
    choice = rng.random()
    if choice < 0.35:
        return "ellipse", (cx, cy, size, size * rng.uniform(0.3, 1.0), rng.uniform(0, np.pi))
    if choice < 0.55:  # thin structure: a long narrow bar
        length, thickness, angle = size * rng.uniform(2, 5), rng.uniform(1.5, 5.0), rng.uniform(0, np.pi)
        direction = np.array([np.cos(angle), np.sin(angle)])
        normal = np.array([-direction[1], direction[0]])
        corners = [np.array([cx, cy]) + sx * direction * length / 2 + sy * normal * thickness / 2
                   for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        return "polygon", (_counter_clockwise(np.array(corners)),)
    count = int(rng.integers(3, 9))
    angles = np.sort(rng.uniform(0, 2 * np.pi, count))
    radii = size * rng.uniform(0.6, 1.0, count)
    points = np.stack([cx + radii * np.cos(angles), cy + radii * np.sin(angles)], axis=1)
    hull = cv2.convexHull(points.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    return "polygon", (_counter_clockwise(hull),)


def _counter_clockwise(vertices: np.ndarray) -> np.ndarray:
    """Order for the inside test: (x1-x0)(y-y0) - (y1-y0)(x-x0) >= 0 inside (y axis points down)."""
    area = 0.5 * np.sum(vertices[:, 0] * np.roll(vertices[:, 1], -1) - np.roll(vertices[:, 0], -1) * vertices[:, 1])
    return vertices if area > 0 else vertices[::-1].copy()


def _scene(rng: np.random.Generator, config: SceneConfig) -> list[_Surface]:
    height, width = config.height, config.width
    margin = int(np.ceil(config.max_disparity * 1.2)) + 8
    surfaces = []
    # Background: far, gently slanted, covering everything.
    c = rng.uniform(0.5, 0.25 * config.max_disparity)
    a, b = rng.uniform(-0.05, 0.05) * c / width * 4, rng.uniform(-0.2, 0.4) * c / height
    texture = _texture(rng, height, width + margin, config.texture_kinds)
    surfaces.append(_Surface(a, b, c, "everywhere", (), texture, margin))
    for _ in range(int(rng.integers(config.min_surfaces, config.max_surfaces + 1))):
        centre = rng.uniform(2.0, config.max_disparity)
        slanted = rng.random() < 0.5
        a = rng.uniform(-0.15, 0.15) if slanted else 0.0
        b = rng.uniform(-0.15, 0.15) if slanted else 0.0
        shape, params = _shape(rng, height, width)
        sx, sy = (params[0], params[1]) if shape == "ellipse" else tuple(params[0].mean(axis=0))
        c = centre - a * sx - b * sy
        texture = _texture(rng, height, width + margin, config.texture_kinds)
        surfaces.append(_Surface(a, b, c, shape, params, texture, margin))
    return surfaces


def _render(surfaces: list[_Surface], height: int, width: int, *, right: bool):
    """Image (H, W, 3) float, disparity (H, W) float32 for one view by nearest-surface ray casting."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    best = np.full((height, width), -np.inf)
    image = np.zeros((height, width, 3), np.float32)
    for surface in surfaces:
        if right:
            # Surface point seen at right pixel (xr, y): x - d(x, y) = xr  =>  x = (xr + b y + c) / (1 - a).
            x_left = (xx + surface.b * yy + surface.c) / (1.0 - surface.a)
        else:
            x_left = xx
        disparity = surface.disparity(x_left, yy)
        visible = surface.contains(x_left, yy) & (disparity > best) & (disparity > 0)
        if not visible.any():
            continue
        best = np.where(visible, disparity, best)
        map_x = (x_left + surface.texture_offset).astype(np.float32)
        painted = cv2.remap(surface.texture, map_x, yy.astype(np.float32), cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REFLECT)
        image[visible] = painted[visible]
    return image, best.astype(np.float32)


def generate_pair(seed: int, config: SceneConfig = SceneConfig()) -> GeneratedPair:
    """One deterministic scene rendered in both views (no photometric augmentation)."""
    rng = np.random.default_rng(seed)
    surfaces = _scene(rng, config)
    left, disparity_left = _render(surfaces, config.height, config.width, right=False)
    right, disparity_right = _render(surfaces, config.height, config.width, right=True)
    occlusion = occlusion_mask(disparity_left, disparity_right)
    return GeneratedPair(left=_to_uint8(left), right=_to_uint8(right), disparity_left=disparity_left,
                         disparity_right=disparity_right, occlusion_left=occlusion)


def occlusion_mask(disparity_left: np.ndarray, disparity_right: np.ndarray, *, tolerance: float = 0.5) -> np.ndarray:
    """True where a left pixel is hidden in the right view (or falls outside it): the right view at
    x - d sees something nearer (a larger disparity)."""
    height, width = disparity_left.shape
    xx = np.arange(width, dtype=np.float32)[None, :] - disparity_left
    outside = xx < 0
    sampled = cv2.remap(disparity_right, np.clip(xx, 0, width - 1).astype(np.float32),
                        np.repeat(np.arange(height, dtype=np.float32)[:, None], width, axis=1), cv2.INTER_NEAREST)
    return outside | (sampled > disparity_left + tolerance)


def photometric_augment(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-view gain, gamma, sensor noise and blur, as real camera pairs differ. uint8 in, uint8 out."""
    value = image.astype(np.float32) / 255.0
    value = np.clip(value * rng.uniform(0.8, 1.2) + rng.uniform(-0.05, 0.05), 0, 1) ** rng.uniform(0.8, 1.25)
    if rng.random() < 0.3:
        value = cv2.GaussianBlur(value, (0, 0), rng.uniform(0.3, 1.0))
    value = value + rng.normal(0, rng.uniform(0, 0.02), value.shape).astype(np.float32)
    return _to_uint8(value)


def _to_uint8(image: np.ndarray) -> np.ndarray:
    return (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)
