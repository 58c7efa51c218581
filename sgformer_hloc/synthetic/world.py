"""What a synthetic world is made of: textured planes, the world (planes and lamps), pinhole
cameras and lighting (shading and camera response parameters)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from .. import geometry as geo
from .textures import _rng


@dataclass
class Plane:
    """A textured rectangle. Texel ``(a, b)`` (column, row) is centred at the world point
    ``origin + (a + 0.5) * axis_u + (b + 0.5) * axis_v``; the rectangle spans the whole texture."""

    origin: np.ndarray
    axis_u: np.ndarray  # world displacement of one texel along the texture columns
    axis_v: np.ndarray  # ... along the texture rows
    texture: np.ndarray  # (Ht, Wt, 3) uint8 RGB
    name: str = ""
    _pyramid: list | None = field(default=None, repr=False, compare=False)

    @classmethod
    def from_rectangle(cls, origin: Sequence[float], u_dir: Sequence[float], v_dir: Sequence[float],
                       width: float, height: float, texture: np.ndarray, name: str = "") -> "Plane":
        """Rectangle of ``width`` x ``height`` metres with corner ``origin``, spanned by ``u_dir`` (texture
        columns) and ``v_dir`` (texture rows, usually downwards)."""
        u = np.asarray(u_dir, np.float64) / np.linalg.norm(u_dir)
        v = np.asarray(v_dir, np.float64) / np.linalg.norm(v_dir)
        ht, wt = texture.shape[:2]
        return cls(np.asarray(origin, np.float64), u * width / wt, v * height / ht, texture, name)

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.axis_u, self.axis_v)
        return n / np.linalg.norm(n)

    @property
    def corners(self) -> np.ndarray:
        """(4, 3) world corners, in order (0,0), (W,0), (W,H), (0,H) of the texture."""
        ht, wt = self.texture.shape[:2]
        u, v = self.axis_u * wt, self.axis_v * ht
        return np.stack([self.origin, self.origin + u, self.origin + u + v, self.origin + v])

    def texel_to_world(self, ab: np.ndarray) -> np.ndarray:
        """Texel coordinates (N, 2) (pixel-centre-at-integer frame of the texture) -> world (N, 3)."""
        ab = np.asarray(ab, np.float64).reshape(-1, 2) + 0.5
        return self.origin + ab[:, :1] * self.axis_u + ab[:, 1:] * self.axis_v

    def pyramid(self) -> list[np.ndarray]:
        """Mip-map levels (``cv2.pyrDown``: level-l texel i is centred at level-0 texel ``2**l * i``)."""
        if self._pyramid is None:
            levels = [self.texture.astype(np.float32) / 255.0]
            while min(levels[-1].shape[:2]) >= 16:
                levels.append(cv2.pyrDown(levels[-1]))
            self._pyramid = levels
        return self._pyramid


@dataclass
class World:
    """Planes plus optional light sources (street lamps for night renders)."""

    planes: list[Plane]
    lamps: list[np.ndarray] = field(default_factory=list)
    name: str = "world"

    def add_box(self, center_xy: Sequence[float], size: Sequence[float], height: float, yaw_deg: float,
                textures: Sequence[np.ndarray], name: str = "box") -> None:
        """Add a box standing on the ground (4 sides + top) rotated by ``yaw_deg`` about z."""
        c, (sx, sy) = np.asarray(center_xy, np.float64), size
        a = np.deg2rad(yaw_deg)
        ex, ey = np.array([np.cos(a), np.sin(a), 0.0]), np.array([-np.sin(a), np.cos(a), 0.0])
        base = np.array([c[0], c[1], 0.0])
        foot = [base - ex * sx / 2 - ey * sy / 2, base + ex * sx / 2 - ey * sy / 2,
                base + ex * sx / 2 + ey * sy / 2, base - ex * sx / 2 + ey * sy / 2]
        up = np.array([0.0, 0.0, height])
        for i in range(4):
            p, q = foot[i], foot[(i + 1) % 4]
            self.planes.append(Plane.from_rectangle(p + up, q - p, -up, np.linalg.norm(q - p), height,
                                                    textures[i % len(textures)], f"{name}_side{i}"))
        self.planes.append(Plane.from_rectangle(foot[0] + up, ex, ey, sx, sy, textures[4 % len(textures)],
                                                f"{name}_top"))


@dataclass
class Camera:
    """Pinhole camera: intrinsics ``K`` (COLMAP frame), world-to-camera pose, image size."""

    K: np.ndarray
    T_w2c: np.ndarray
    width: int
    height: int
    name: str = ""

    @property
    def center(self) -> np.ndarray:
        return geo.camera_center(self.T_w2c)

    @property
    def size(self) -> tuple[int, int]:
        return self.width, self.height

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> hloc-frame pixels (N, 2) and depths (N,)."""
        uv, z = geo.project(geo.transform_points(self.T_w2c, points_world), self.K)
        return uv - geo.HLOC_TO_COLMAP, z

    def unproject(self, kpts_hloc: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """hloc-frame pixels (N, 2) with z-depths (N,) -> world points (N, 3)."""
        pts = geo.unproject(np.asarray(kpts_hloc) + geo.HLOC_TO_COLMAP, depth, self.K)
        return geo.transform_points(geo.invert_pose(self.T_w2c), pts)

    def scaled(self, s: float) -> "Camera":
        """The same camera with an image ``s`` times larger (exact in the COLMAP frame)."""
        return Camera(geo.scale_intrinsics(self.K, s), self.T_w2c, int(round(self.width * s)),
                      int(round(self.height * s)), self.name)

    @classmethod
    def looking_at(cls, center: Sequence[float], target: Sequence[float], width: int, height: int,
                   fov_deg: float = 60.0, roll_deg: float = 0.0, name: str = "") -> "Camera":
        """Camera at ``center`` looking at ``target`` with a horizontal field of view ``fov_deg``."""
        f = geo.focal_from_fov(width, fov_deg)
        T = geo.look_at(center, target)
        if roll_deg:
            T = geo.pose_matrix(geo.rotation_about_axis([0, 0, 1], roll_deg), np.zeros(3)) @ T
        return cls(geo.intrinsics_matrix(f, f, width / 2, height / 2), T, width, height, name)


@dataclass
class Lighting:
    """Scene lighting (ambient, sun, lamps; per-pixel diffuse shading) and camera response.

    Image formation: ``rgb = texture * shade``, then ``* brightness * colour_gain`` (and an optional
    smooth spatial gain field), ``** gamma`` (> 1 darkens), Gaussian blur, additive sensor noise.
    """

    ambient: float = 1.0
    sun_direction: np.ndarray | None = None  # world vector towards the sun
    sun_strength: float = 0.0
    sun_colour: tuple[float, float, float] = (1.0, 0.97, 0.9)
    lamps: list[np.ndarray] = field(default_factory=list)
    lamp_strength: float = 0.0
    lamp_radius: float = 4.0
    lamp_colour: tuple[float, float, float] = (1.0, 0.78, 0.5)
    sky_colour: tuple[float, float, float] = (0.62, 0.72, 0.85)
    gamma: float = 1.0
    brightness: float = 1.0
    colour_gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    spatial_gain: float = 0.0
    noise_std: float = 0.0  # in 0..255 units
    blur_sigma: float = 0.0
    seed: int = 0

    @classmethod
    def neutral(cls) -> "Lighting":
        return cls()

    @classmethod
    def day(cls, rng: np.random.Generator | int | None = None, variation: float = 1.0) -> "Lighting":
        """Daylight: sun at a random azimuth/elevation, mild exposure and colour changes."""
        rng = _rng(rng)
        az, el = rng.uniform(0, 2 * np.pi), np.deg2rad(rng.uniform(20, 60))
        return cls(ambient=rng.uniform(0.6, 0.75), sun_strength=rng.uniform(0.3, 0.5),
                   sun_direction=np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)]),
                   gamma=float(np.exp(rng.normal(0, 0.12 * variation))),
                   brightness=float(np.exp(rng.normal(0, 0.1 * variation))),
                   colour_gain=tuple(np.exp(rng.normal(0, 0.04 * variation, 3))),
                   noise_std=rng.uniform(0.5, 2.0), blur_sigma=rng.uniform(0, 0.4) * variation,
                   seed=int(rng.integers(2**31)))

    @classmethod
    def night(cls, rng: np.random.Generator | int | None = None, lamps: Sequence[np.ndarray] = ()) -> "Lighting":
        """Night: weak ambient light, orange street lamps, strong darkening gamma, colour shift, sensor
        noise and slight blur."""
        rng = _rng(rng)
        return cls(ambient=rng.uniform(0.1, 0.18), lamps=list(lamps), lamp_strength=rng.uniform(1.0, 1.5),
                   lamp_radius=rng.uniform(3.5, 5.0), sky_colour=(0.03, 0.04, 0.08),
                   gamma=rng.uniform(1.6, 2.1), brightness=rng.uniform(0.8, 1.0),
                   colour_gain=(1.0, rng.uniform(0.78, 0.9), rng.uniform(0.5, 0.65)),
                   noise_std=rng.uniform(3.0, 7.0), blur_sigma=rng.uniform(0.4, 1.0),
                   seed=int(rng.integers(2**31)))

    @classmethod
    def illumination_change(cls, rng: np.random.Generator | int | None = None, strength: float = 1.0) -> "Lighting":
        """Photometric change of a fixed view (HPatches ``i_`` style): exposure, gamma, colour cast,
        a smooth spatial gain field (local light), noise, blur."""
        rng = _rng(rng)
        return cls(gamma=float(np.exp(rng.normal(0, 0.35 * strength))),
                   brightness=float(np.exp(rng.uniform(-0.9, 0.4) * strength)),
                   colour_gain=tuple(np.exp(rng.normal(0, 0.15 * strength, 3))),
                   spatial_gain=rng.uniform(0.1, 0.5) * strength, noise_std=rng.uniform(1, 4),
                   blur_sigma=rng.uniform(0, 0.8), seed=int(rng.integers(2**31)))
