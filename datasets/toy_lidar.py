"""Toy world, LiDAR: a spinning scanner on the ego, ray-cast into the scenes the cameras see.

A 32-beam scanner like nuScenes' (an HDL-32E: beams evenly from -30 to +10 degrees, a few hundred
firings per turn) sits at LIDAR_TOP on the ego. Like the cameras it is rigid on the ego, so every
beam's direction, and where it would meet the road (z = 0) and the kerbside surface
(z = kerb_height), are fixed in the ego frame: `Scanner` computes them once per configuration.
A sweep (`sweep`) reads the scene's ground raster (toy_render's, one coarse level) along each beam:

- off the road (the palette's verge, island and kerb texels) the ground is raised kerb_height: a
  beam that meets a raised texel at that height lands on top; one that first meets a raised texel
  lower down hits a kerb's vertical face (placed by a few bisection steps along the beam); else
  it lands on the road, asphalt or paint;
- vehicles (boxes) and poles and trees (cylinders) are intersected with toy_render's ray_box and
  ray_cylinder, each over the beams of its azimuth sector only; the nearest hit wins, so they
  cast LiDAR shadows on the ground behind them;
- intensity is a reflectivity per palette entry (paint far brighter than asphalt, kerbside in
  between) or per occluder kind, plus mild noise; the range has ~2 cm of noise along the beam
  (both scaled by cfg.noise, deterministic per (scene seed, frame) so random access is safe);
  a beam that hits nothing within lidar_range returns no point.

Not modelled: the cameras still see a flat world (a 15 cm step is below what their pixels
would show); the ego's own body (real pipelines drop its returns), the scanner's motion during a
turn, beam divergence, multiple returns, range or incidence fall-off of the intensity, dropouts.
Points are in the ego frame (docs/conventions.md, "Coordinates": x forward, y left, z up).
"""
from __future__ import annotations

import math

import numpy as np

from datasets.toy_config import LIDAR_TOP, ToyConfig
from datasets.toy_render import (
    CHUNK,
    PALETTE,
    boxes_and_cylinders,
    ground_texture,
    ray_box,
    ray_cylinder,
    read_ground,
)
from datasets.toy_scene import Scene

REFLECTIVITY = dict(verge=0.25, asphalt=0.08, island=0.25, kerb=0.4, white=0.85, yellow=0.7)  # by palette
VEHICLE_REFLECTIVITY, POLE_REFLECTIVITY = 0.5, 0.3
_RAISED = np.array([k in ("verge", "island", "kerb") for k in PALETTE])  # palette index -> kerbside
_REFLECT = np.array([REFLECTIVITY[k] for k in PALETTE])
_LEVEL = 1  # the ground texture level read: texels 2^_LEVEL * cfg.texel (0.2 m by default)
_STEPS = 4  # samples along a beam's way down through the kerbside layer (where it may cross a kerb)
_BISECT = 6  # bisection steps placing a kerb-face hit, to 1 / (_STEPS * 2^_BISECT) of that way
_STREAM = 1  # the sweep's noise stream, [seed, frame, _STREAM], apart from the cameras' [seed, frame]


class Scanner:
    """The beams of a config, fixed in the ego frame for every frame: directions (A, B, 3) unit,
    azimuth-major (A = lidar_azimuths firings, B = lidar_beams), and, for the beams that go down
    far enough to meet the ground within max_range metres, where they cross the kerbside layer."""

    def __init__(self, cfg: ToyConfig, max_range: float):
        self.origin, self.max_range = np.array(LIDAR_TOP, dtype=np.float64), max_range
        self.azimuths, self.beams = cfg.lidar_azimuths, cfg.lidar_beams
        el = np.radians(np.linspace(*cfg.lidar_elevation, cfg.lidar_beams))  # (B,)
        az = 2 * np.pi * np.arange(cfg.lidar_azimuths)[:, None] / cfg.lidar_azimuths  # (A, 1) from x, to y
        cos_el = np.cos(el)
        self.dirs = np.stack(np.broadcast_arrays(np.cos(az) * cos_el, np.sin(az) * cos_el, np.sin(el)),
                             axis=-1)  # (A, B, 3)
        dz, oz = self.dirs[..., 2].ravel(), self.origin[2]
        with np.errstate(divide="ignore"):
            t_top = np.where(dz < 0, (cfg.kerb_height - oz) / dz, np.inf)  # where a beam is at kerb_height
            t_road = np.where(dz < 0, -oz / dz, np.inf)  # and z = 0
        self.ground = np.flatnonzero(t_top <= max_range)  # (G,) beams that may return from the ground
        g = self.ground
        self.t = t_top[g, None] + (t_road[g] - t_top[g])[:, None] * np.linspace(0, 1, _STEPS + 1)  # (G, S+1)
        self.xy = self.origin[:2] + self.t[..., None] * self.dirs.reshape(-1, 3)[g, None, :2]  # (G, S+1, 2)
        self.reach = float(np.hypot(*self.xy.reshape(-1, 2).T).max(initial=0.0))  # farthest ground sample


def _ground(scene: Scene, scanner: Scanner, index: int, cfg: ToyConfig) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameters (G,) and reflectivities (G,) of the ground hits of the scanner's ground
    beams: the kerbside top, a kerb face, or the road (the module docstring)."""
    if scene.lidar_ground is None:
        scene.lidar_ground = {}
    chunk, res = index // CHUNK, cfg.texel * 2 ** _LEVEL
    if chunk not in scene.lidar_ground:  # a raster per chunk of frames, as the cameras'
        poses = scene.poses[chunk * CHUNK:(chunk + 1) * CHUNK]
        reach = [0.0] * _LEVEL + [scanner.reach]  # only level _LEVEL is drawn
        scene.lidar_ground[chunk] = ground_texture(scene, cfg, reach, poses)[_LEVEL]
    level = scene.lidar_ground[chunk]
    x, y, yaw = scene.poses[index]
    c, s = math.cos(yaw), math.sin(yaw)

    def ink_at(px, py):  # ego-frame points (...) -> palette indices
        return read_ground(level, c * px - s * py + x, s * px + c * py + y, res)
    ink = ink_at(scanner.xy[..., 0], scanner.xy[..., 1])  # (G, S+1)
    raised = _RAISED[ink]
    first, some = np.argmax(raised, axis=1), raised.any(1)  # the first sample on a raised texel
    k = np.where(some, first, _STEPS)  # 0: the top itself; none raised: the road at the last sample
    rows = np.arange(len(k))
    t, hit_ink = scanner.t[rows, k], ink[rows, k]
    cross = np.flatnonzero(some & (first > 0))  # entered a raised texel below the top: a kerb face
    if len(cross):
        lo, hi = scanner.t[cross, k[cross] - 1], t[cross]
        d = scanner.dirs.reshape(-1, 3)[scanner.ground[cross]]
        o = scanner.origin
        for _ in range(_BISECT):
            mid = (lo + hi) / 2
            m_ink = ink_at(o[0] + mid * d[:, 0], o[1] + mid * d[:, 1])
            up = _RAISED[m_ink]
            hi, lo = np.where(up, mid, hi), np.where(up, lo, mid)
            hit_ink[cross] = np.where(up, m_ink, hit_ink[cross])
        t[cross] = hi
    return t, _REFLECT[hit_ink]


def sweep(scene: Scene, scanner: Scanner, index: int, cfg: ToyConfig) -> np.ndarray:
    """The LiDAR sweep of frame `index` of a scene: (P, 4) float32 x, y, z ego metres, intensity
    in [0, 1], one point per beam that returns within the scanner's range."""
    a_n, b_n = scanner.azimuths, scanner.beams
    t = np.full(a_n * b_n, np.inf)
    refl = np.zeros(a_n * b_n)
    t[scanner.ground], refl[scanner.ground] = _ground(scene, scanner, index, cfg)
    t, refl = t.reshape(a_n, b_n), refl.reshape(a_n, b_n)
    o, step = scanner.origin, 2 * np.pi / a_n
    boxes, cyls = boxes_and_cylinders(scene, index, scanner.max_range / 0.75)  # poles are kept to 0.75 reach
    shapes = [(bx, by, math.hypot(ln, wd) / 2, VEHICLE_REFLECTIVITY,
               lambda d, b=(bx, by, byaw, ln, wd, ht): ray_box(o, d, *b)[0])
              for bx, by, byaw, ln, wd, ht, _ in boxes]
    shapes += [(cx, cy, r, POLE_REFLECTIVITY, lambda d, c=(cx, cy, r, ht): ray_cylinder(o, d, *c))
               for cx, cy, r, ht, _ in cyls]
    for cx, cy, radius, reflectivity, hit in shapes:
        dist = math.hypot(cx - o[0], cy - o[1])
        if dist - radius > scanner.max_range:
            continue
        if dist <= radius:  # around the scanner: every azimuth
            sector = np.arange(a_n)
        else:  # the firings whose azimuth passes the shape's bounding circle
            centre, half = math.atan2(cy - o[1], cx - o[0]), math.asin(radius / dist)
            lo, hi = math.ceil((centre - half) / step), math.floor((centre + half) / step)
            sector = np.arange(lo, hi + 1) % a_n
        t_hit = hit(scanner.dirs[sector])  # (k, B)
        nearer = t_hit < t[sector]
        t[sector] = np.where(nearer, t_hit, t[sector])
        refl[sector] = np.where(nearer, reflectivity, refl[sector])
    keep = np.flatnonzero(t.ravel() <= scanner.max_range)
    t, refl = t.ravel()[keep], refl.ravel()[keep]
    rng = np.random.default_rng([scene.seed, index, _STREAM])  # per-frame noise, random access safe
    t = t + 0.02 * cfg.noise * rng.standard_normal(len(t))  # range noise along the beam
    refl = np.clip(refl + 0.03 * cfg.noise * rng.standard_normal(len(t)), 0, 1)
    xyz = o + t[:, None] * scanner.dirs.reshape(-1, 3)[keep]
    return np.concatenate([xyz, refl[:, None]], axis=1).astype(np.float32)
