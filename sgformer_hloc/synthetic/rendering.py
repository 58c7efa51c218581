"""The exact renderer: per-plane homographies, z-buffer rasterization with analytic depth,
trilinear mip-mapped texture sampling, Lambertian shading (sun, lamps), sky, and the camera
response of :class:`~sgformer_hloc.synthetic.world.Lighting` (:func:`apply_photometric`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from .. import geometry as geo
from .textures import multiscale_noise
from .world import Camera, Lighting, Plane, World

_INDEX_TO_COLMAP = geo.pixel_shift_homography(0.5, 0.5)  # pixel index -> continuous (corner) frame
_COLMAP_TO_INDEX = geo.pixel_shift_homography(-0.5, -0.5)


def apply_photometric(image: np.ndarray | None, lighting: Lighting, linear: np.ndarray | None = None) -> np.ndarray:
    """Camera response of :class:`Lighting` (gain, spatial gain, gamma, blur, noise) -> uint8.

    Pass a uint8 ``image`` or a float ``linear`` image in [0, 1] (already shaded).
    """
    img = linear if linear is not None else image.astype(np.float32) / 255.0
    rng = np.random.default_rng(lighting.seed)
    img = img * (lighting.brightness * np.asarray(lighting.colour_gain, np.float32))
    h, w = img.shape[:2]
    if lighting.spatial_gain > 0:
        field_ = multiscale_noise(rng, h, w, min_cell=max(h, w) / 8, max_cell=max(h, w) / 1.5)
        img = img * np.exp(lighting.spatial_gain * np.tanh(field_))[..., None]
    img = np.clip(img, 0, 1) ** lighting.gamma
    if lighting.blur_sigma > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), lighting.blur_sigma)
    img = img * 255.0
    if lighting.noise_std > 0:
        img = img + rng.normal(0, lighting.noise_std, img.shape).astype(np.float32)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


@dataclass
class Render:
    image: np.ndarray  # (H, W, 3) uint8 RGB
    depth: np.ndarray  # (H, W) float32 camera z, 0 where no surface
    plane_ids: np.ndarray  # (H, W) int32 index into world.planes, -1 = background


def _clip_near(points_cam: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a convex polygon (N, 3) against the plane z = near."""
    out = []
    for i in range(len(points_cam)):
        a, b = points_cam[i], points_cam[(i + 1) % len(points_cam)]
        if a[2] >= near:
            out.append(a)
        if (a[2] >= near) != (b[2] >= near):
            out.append(a + (near - a[2]) / (b[2] - a[2]) * (b - a))
    return np.array(out).reshape(-1, 3)


def _plane_to_camera(plane: Plane, K: np.ndarray, T_w2c: np.ndarray) -> np.ndarray:
    """Homography G: image pixel index -> level-0 texel index of the plane (the inverse of the
    texture-to-image homography ``K [R u | R v | R o + t]`` conjugated by the half-pixel shifts)."""
    R, t = T_w2c[:3, :3], T_w2c[:3, 3]
    M = np.stack([R @ plane.axis_u, R @ plane.axis_v, R @ plane.origin + t], axis=1)
    H_tex_to_img = _COLMAP_TO_INDEX @ K @ M @ _INDEX_TO_COLMAP
    return np.linalg.inv(H_tex_to_img)


def _rasterize(world: World, K: np.ndarray, T_w2c: np.ndarray, width: int, height: int,
               with_colour: bool, near: float = 0.05) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """Z-buffer the planes of ``world``: colour (float RGB, optional), depth (inf = none), plane ids."""
    zbuf = np.full((height, width), np.inf, np.float64)
    ids = np.full((height, width), -1, np.int32)
    colour = np.zeros((height, width, 3), np.float32) if with_colour else None
    for index, plane in enumerate(world.planes):
        corners = _clip_near(geo.transform_points(T_w2c, plane.corners), near)
        if len(corners) < 3:
            continue
        uv = geo.project(corners, K)[0] - 0.5
        x0, y0 = max(0, int(np.floor(uv[:, 0].min())) - 1), max(0, int(np.floor(uv[:, 1].min())) - 1)
        x1, y1 = min(width, int(np.ceil(uv[:, 0].max())) + 2), min(height, int(np.ceil(uv[:, 1].max())) + 2)
        if x0 >= x1 or y0 >= y1:
            continue
        G = _plane_to_camera(plane, K, T_w2c)
        ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float64)
        g = G[:, 0, None, None] * xs + G[:, 1, None, None] * ys + G[:, 2, None, None]
        ht, wt = plane.texture.shape[:2]
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b = g[0] / g[2], g[1] / g[2]  # texel index coordinates
            z = _depth_of_plane(plane, K, T_w2c, xs, ys)
        valid = (z > near) & (a >= -0.5) & (a < wt - 0.5) & (b >= -0.5) & (b < ht - 0.5)
        closer = valid & (z < zbuf[y0:y1, x0:x1])
        if not closer.any():
            continue
        zbuf[y0:y1, x0:x1][closer] = z[closer]
        ids[y0:y1, x0:x1][closer] = index
        if with_colour:
            colour[y0:y1, x0:x1][closer] = _sample_mipmapped(
                plane.pyramid(), G @ geo.pixel_shift_homography(x0, y0), (x1 - x0, y1 - y0), closer)
    return colour, zbuf, ids


def _depth_of_plane(plane: Plane, K: np.ndarray, T_w2c: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Camera z of the ray-plane intersection for pixel indices (xs, ys): ``z = (n . p) / (n . K^-1 x)``."""
    R, t = T_w2c[:3, :3], T_w2c[:3, 3]
    n_c = R @ plane.normal
    d = n_c @ (R @ plane.origin + t)
    Kinv = np.linalg.inv(K)
    ray_dot = (n_c @ Kinv[:, 0]) * (xs + 0.5) + (n_c @ Kinv[:, 1]) * (ys + 0.5) + n_c @ Kinv[:, 2]
    return d / ray_dot


def _sample_mipmapped(pyramid: list[np.ndarray], G: np.ndarray, size: tuple[int, int], mask: np.ndarray,
                      border: int = cv2.BORDER_REPLICATE) -> np.ndarray:
    """Trilinear (mip-mapped) lookup of a texture through the homography G (destination pixel ->
    level-0 texel, pixel-centre-at-integer frames) at the pixels of ``mask`` (H, W) -> (M, 3).

    The mip level is log2 of the footprint, texels per pixel = sqrt(|det J|) with
    ``|det J| = |det G| / g3^3`` for the projective map ``p -> G p``.
    """
    ys, xs = np.nonzero(mask)
    g3 = G[2, 0] * xs + G[2, 1] * ys + G[2, 2]
    footprint = np.sqrt(np.abs(np.linalg.det(G)) / np.abs(g3) ** 3)
    level = np.clip(np.log2(np.maximum(footprint, 1.0)), 0, len(pyramid) - 1)
    lo = np.floor(level).astype(np.int64)
    frac = (level - lo).astype(np.float32)[:, None]
    out = np.zeros((int(mask.sum()), 3), np.float32)
    for lv in range(int(lo.min()), min(int(lo.max()) + 2, len(pyramid))):
        weight = np.where(lo == lv, 1 - frac[:, 0], 0) + np.where(lo + 1 == lv, frac[:, 0], 0)
        if not weight.any():
            continue
        G_l = np.diag([0.5**lv, 0.5**lv, 1.0]) @ G
        warped = cv2.warpPerspective(pyramid[lv], G_l, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                     borderMode=border)
        out += warped[mask] * weight[:, None].astype(np.float32)
    return out


def _shade(world: World, camera: Camera, depth: np.ndarray, ids: np.ndarray, lighting: Lighting) -> np.ndarray:
    """Per-pixel RGB irradiance (H, W, 3) from ambient, sun and lamps (Lambertian, on the side of
    each plane that faces the camera)."""
    h, w = depth.shape
    shade = np.full((h, w, 3), lighting.ambient, np.float32)
    fg = ids >= 0
    if not fg.any():
        return shade
    normals = np.stack([p.normal for p in world.planes])
    origins = np.stack([p.origin for p in world.planes])
    normals *= np.where(np.sum(normals * (camera.center - origins), 1, keepdims=True) < 0, -1.0, 1.0)
    per_plane = np.full((len(normals), 3), lighting.ambient, np.float32)
    if lighting.sun_strength > 0 and lighting.sun_direction is not None:
        sun = np.asarray(lighting.sun_direction, np.float64)
        cos = np.clip(normals @ (sun / np.linalg.norm(sun)), 0, None)
        per_plane += ((lighting.sun_strength * cos)[:, None] * np.asarray(lighting.sun_colour)).astype(np.float32)
    shade[fg] = per_plane[ids[fg]]
    if lighting.lamps and lighting.lamp_strength > 0:
        ys, xs = np.nonzero(fg)
        pts = camera.unproject(np.stack([xs, ys], 1).astype(np.float64), depth[ys, xs]).astype(np.float32)
        n = normals.astype(np.float32)[ids[ys, xs]]
        acc = np.zeros(len(pts), np.float32)
        inv_r2 = np.float32(1.0 / lighting.lamp_radius**2)
        for lamp in lighting.lamps:
            d = np.asarray(lamp, np.float32) - pts
            dist2 = np.einsum("ij,ij->i", d, d)
            cos = np.clip(np.einsum("ij,ij->i", n, d) / np.sqrt(dist2 + 1e-12), 0, None)
            acc += (0.25 + 0.75 * cos) / (1 + dist2 * inv_r2)
        shade[ys, xs] += (lighting.lamp_strength * acc)[:, None] * np.asarray(lighting.lamp_colour, np.float32)
    return shade


def render(world: World, camera: Camera, lighting: Lighting | None = None, supersample: int = 2,
           near: float = 0.05) -> Render:
    """Render ``world`` seen by ``camera``.

    Args:
        world: the planes (and lamps) to draw.
        camera: intrinsics (COLMAP frame), world-to-camera pose and image size.
        lighting: shading and camera response; ``None`` = neutral (texture colours, no noise).
        supersample: colour is rendered at this factor and area-downsampled (anti-aliased edges).
            Exact: in the COLMAP frame, the mean of an s x s block of sub-pixel centres is the pixel
            centre. Depth and plane ids are computed at the output resolution (no mixing).
        near: near clipping distance (metres).

    Returns:
        :class:`Render` with the uint8 RGB image, the float32 depth (camera z, 0 = background) and
        the plane index of every pixel.
    """
    lighting = lighting or Lighting.neutral()
    w, h = camera.width, camera.height
    if supersample > 1:
        big = camera.scaled(supersample)
        colour, _, big_ids = _rasterize(world, big.K, big.T_w2c, big.width, big.height, True, near)
        colour[big_ids < 0] = _sky(big.height, big.width, lighting)[big_ids < 0]
        colour = cv2.resize(colour, (w, h), interpolation=cv2.INTER_AREA)
        _, zbuf, ids = _rasterize(world, camera.K, camera.T_w2c, w, h, False, near)
    else:
        colour, zbuf, ids = _rasterize(world, camera.K, camera.T_w2c, w, h, True, near)
        colour[ids < 0] = _sky(h, w, lighting)[ids < 0]
    depth = np.where(np.isfinite(zbuf), zbuf, 0.0).astype(np.float32)
    shade = _shade(world, camera, depth, ids, lighting)
    colour = np.where((ids >= 0)[..., None], colour * shade, colour)
    return Render(apply_photometric(None, lighting, linear=colour), depth, ids)


def _sky(h: int, w: int, lighting: Lighting) -> np.ndarray:
    rows = np.linspace(1.1, 0.8, h, dtype=np.float32)[:, None, None]
    return np.broadcast_to(rows * np.asarray(lighting.sky_colour, np.float32), (h, w, 3))


def render_views(world: World, cameras: Sequence[Camera], lightings: Sequence[Lighting | None] | None = None,
                 supersample: int = 2) -> list[Render]:
    """Render every camera (with its lighting, default neutral)."""
    lightings = lightings or [None] * len(cameras)
    return [render(world, c, l, supersample) for c, l in zip(cameras, lightings)]
