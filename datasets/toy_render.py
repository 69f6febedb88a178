"""Toy world, rendering: a ring of nuScenes-like pinhole cameras and a ray-casting renderer.

Every camera is rigid on the ego and the toy world's ground is flat (z = 0), so the ground point
each pixel's ray hits is fixed in the ego frame: `Rig` casts the rays once per configuration, and
a frame only moves those hits into the global frame and reads the scene's ground texture there
(verge, asphalt, islands, kerbs, paint, zebras; a small mip pyramid picked by each ray's ground
footprint), with world-fixed grain, soft shadows, haze and sky. Occluders (vehicles as boxes with
a ground shadow, poles and trees as cylinders) are ray-intersected where they project, behind a
z-buffer, so they hide the map; then lighting, vignetting and sensor noise.

Conventions (docs/conventions.md, "Coordinates"): ego frame x forward, y left, z up (ground at
z = 0), metres; poses are 4x4 `a2b` matrices; cameras are OpenCV-style (x right, y down, z
forward). Image coordinates: pixel (row i, col j) spans u in [j, j+1), v in [i, i+1), so its
centre is (j + 0.5, i + 0.5) and `u / W * 2 - 1` is grid_sample's `align_corners=False` coordinate.
"""
from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw

from datasets.toy_config import CAMERA_RIG, TILE, ToyConfig
from datasets.toy_scene import Scene

# ----------------------------------------------------------------------------------------------
# Cameras
# ----------------------------------------------------------------------------------------------

def camera_rig(cfg: ToyConfig, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Intrinsics (N, 3, 3) and cam2ego (N, 4, 4), float64, of the configured cameras (CAMERA_RIG,
    toy_scene.py) for images of image_size (H, W) pixels.

    Square pixels, principal point at the image centre (W/2, H/2), every camera `cam_height`
    above the ground and pitched down by `cam_pitch` degrees.
    """
    h, w = image_size
    pitch = math.radians(cfg.cam_pitch)
    ks, poses = [], []
    for name in cfg.cameras:
        x, y, yaw, fov = CAMERA_RIG[name]
        f = (w / 2) / math.tan(math.radians(fov) / 2)
        ks.append([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])
        a = math.radians(yaw)
        fwd = np.array([math.cos(a) * math.cos(pitch), math.sin(a) * math.cos(pitch), -math.sin(pitch)])
        right = np.array([math.sin(a), -math.cos(a), 0.0])
        pose = np.eye(4)
        pose[:3, :3] = np.stack([right, np.cross(fwd, right), fwd], axis=1)  # columns: x, y, z of the camera
        pose[:3, 3] = (x, y, cfg.cam_height)
        poses.append(pose)
    return np.array(ks), np.array(poses)


# ----------------------------------------------------------------------------------------------
# Ground texture and the ray-casting camera renderer
# ----------------------------------------------------------------------------------------------

_LEVELS = 4  # ground texture levels, texels 1x, 2x, 4x, 8x cfg.texel (a mip pyramid drawn per level)
CHUNK = 8  # frames that share one ground texture


def _noise_tile() -> np.ndarray:
    """(TILE, TILE, 2) float32 noise, fixed for every world: asphalt grain (fine + blotchy,
    std 1) and a sparse smooth field in [0, 1] of soft shadows (trees, buildings)."""
    rng = np.random.default_rng(20240601)
    f = np.fft.fftfreq(TILE)
    r2 = f[:, None] ** 2 + f[None, :] ** 2

    def smooth(scale):  # white noise low-passed to features of ~scale texels, std 1
        spectrum = np.fft.fft2(rng.standard_normal((TILE, TILE))) * np.exp(-r2 * (np.pi * scale) ** 2)
        x = np.fft.ifft2(spectrum).real
        return (x - x.mean()) / x.std()
    grain = 0.5 * rng.standard_normal((TILE, TILE)) + 0.5 * smooth(6) + smooth(50)
    shade = np.clip((smooth(40) - 0.9) * 1.5, 0, 1)
    return np.stack([grain / grain.std(), shade], axis=-1).astype(np.float32)


PALETTE = ("verge", "asphalt", "island", "kerb", "white", "yellow")  # ground texel values


def ground_texture(scene: Scene, cfg: ToyConfig, reach: list[float], poses: np.ndarray) -> list[tuple]:
    """Rasterise the ground (PIL, palette indices): verge, asphalt, islands, kerbs, paint, zebras.

    Level l has texels 2^l * cfg.texel wide and covers every point within reach[l] metres of the
    ego `poses` (F, 3), the farthest any ray reading level l lands, so the fine levels stay
    small. Returns per level (texels (H_l * W_l,) uint8, W_l, x0, y1)."""
    ink = {k: i for i, k in enumerate(PALETTE)}
    dr, levels = scene.drawing, []
    for lev, r in enumerate(reach):
        if r <= 0:  # no ray reads this level
            levels.append((np.zeros(1, dtype=np.uint8), 1, 0.0, 0.0))
            continue
        res = cfg.texel * 2 ** lev
        lo, hi = poses[:, :2].min(0) - r - 3, poses[:, :2].max(0) + r + 3
        w, h = (max(1, int(math.ceil((hi - lo)[k] / res))) for k in range(2))
        x0, y1 = lo[0], lo[1] + h * res

        def px(pts, x0=x0, y1=y1, res=res):  # metres -> texel coordinates, flat [u0, v0, u1, ...]
            return ((pts - (x0, y1)) * (1 / res, -1 / res)).ravel().tolist()
        img = Image.new("L", (w, h), ink["verge"])
        draw = ImageDraw.Draw(img)
        draw.polygon(px(dr["drivable"]), fill=ink["asphalt"])
        for ring in dr["islands"]:
            draw.polygon(px(ring), fill=ink["island"])
        for pts in dr["kerbs"] + dr["islands"]:
            draw.line(px(pts), fill=ink["kerb"], width=max(1, round(0.35 / res)), joint="curve")
        for pts, colour, metres in dr["paint"]:
            draw.line(px(pts), fill=ink[colour], width=max(1, round(metres / res)), joint="curve")
        for quad in dr["zebras"]:
            draw.polygon(px(quad), fill=ink["white"])
        levels.append((np.asarray(img).reshape(-1), w, float(x0), float(y1)))
    return levels


def read_ground(level: tuple, gx: np.ndarray, gy: np.ndarray, res: float) -> np.ndarray:
    """The palette indices (...) of one level (texels, W, x0, y1) of `ground_texture`, of texels
    `res` metres, at the global points (gx, gy) (...); points off the raster clamp to its ends."""
    tex, width, x0, y1 = level
    flat = ((y1 - gy) / res).astype(np.int32) * width + ((gx - x0) / res).astype(np.int32)
    return tex[np.clip(flat, 0, len(tex) - 1)]


class Rig:
    """Per-sample camera rays of a config, fixed for every frame (the cameras are rigid on the ego
    and the world is flat, so the ground point each ray hits is fixed in the ego frame), for
    images of image_size (H, W) pixels that see the ground up to render_range metres.

    A "sample" is one ray; there are supersample^2 per pixel. Ground samples are stored first
    (grouped by texture level), then the sky; `inv` puts them back into image order.
    """

    def __init__(self, cfg: ToyConfig, image_size: tuple[int, int], render_range: float):
        self.k, self.cam2ego = camera_rig(cfg, image_size)
        self.image_size, self.render_range = tuple(image_size), render_range
        h, w = self.image_size
        ss = cfg.supersample
        hs, ws = h * ss, w * ss
        uu, vv = np.meshgrid((np.arange(ws) + 0.5) / ss, (np.arange(hs) + 0.5) / ss)  # pixel coordinates
        dirs = np.stack([  # (N, hs, ws, 3) ray directions in the ego frame (unnormalised)
            np.stack([(uu - k[0, 2]) / k[0, 0], (vv - k[1, 2]) / k[1, 1], np.ones_like(uu)], -1) @ p[:3, :3].T
            for k, p in zip(self.k, self.cam2ego, strict=True)])
        self.dirs = dirs.astype(np.float32)  # for the occluder tests
        self.origins = self.cam2ego[:, :3, 3]  # (N, 3)
        dz = dirs[..., 2]
        with np.errstate(divide="ignore"):
            t = np.where(dz < -1e-9, -self.origins[:, 2, None, None] / dz, np.inf)  # ray parameter at z = 0
        gx = self.origins[:, 0, None, None] + t * dirs[..., 0]
        gy = self.origins[:, 1, None, None] + t * dirs[..., 1]
        dist = t * np.hypot(dirs[..., 0], dirs[..., 1])
        ground = np.isfinite(t) & (dist < render_range)
        self.depth = np.where(ground, t, np.inf)  # (N, hs, ws) ray parameter of the first hit
        self.ground_x, self.ground_y = np.where(ground, gx, np.nan), np.where(ground, gy, np.nan)
        # texture level from the sample's ground footprint (the smaller of its two extents)
        with np.errstate(invalid="ignore", divide="ignore"):
            fu = np.hypot(np.gradient(gx, axis=2), np.gradient(gy, axis=2))
            fv = np.hypot(np.gradient(gx, axis=1), np.gradient(gy, axis=1))
            level = np.clip(np.floor(np.log2(np.minimum(fu, fv) / cfg.texel)), 0, _LEVELS - 1)
        flat = np.flatnonzero(ground)
        lev = np.nan_to_num(level.ravel()[flat], nan=_LEVELS - 1).astype(int)
        order = np.argsort(lev, kind="stable")
        g_idx, lev = flat[order], lev[order]
        self.g_level = np.searchsorted(lev, np.arange(_LEVELS + 1))  # slice bounds per level
        self.g_x, self.g_y = gx.ravel()[g_idx], gy.ravel()[g_idx]
        far = np.hypot(self.g_x, self.g_y)
        self.reach = [float(far[self.g_level[lev]:self.g_level[lev + 1]].max(initial=0.0))
                      for lev in range(_LEVELS)]  # how far from the ego each level is read
        d = dist.ravel()[g_idx]
        self.g_fog = (1 - np.exp(-d / 60.0)).astype(np.float32)  # scaled by each scene's haze
        fade = np.clip((d - 0.75 * render_range) / (0.25 * render_range), 0, 1)
        self.g_fade = (fade ** 2).astype(np.float32)  # all haze at the render range
        s_idx = np.flatnonzero(~ground)  # sky (and ground beyond the range)
        el = (dirs[..., 2] / np.linalg.norm(dirs, axis=-1)).ravel()[s_idx]
        self.s_mix = np.clip(el * 4, 0, 1).astype(np.float32)[:, None]  # haze at the horizon, sky above
        self.inv = np.argsort(np.concatenate([g_idx, s_idx]))
        yy, xx = np.meshgrid(np.linspace(-1, 1, h), np.linspace(-1, 1, w), indexing="ij")
        self.vignette = (1 - 0.15 * cfg.noise * (xx ** 2 + yy ** 2) / 2).astype(np.float32)[..., None]
        self.tile = _noise_tile()
        size = len(cfg.cameras) * h * w * 3 * 2
        self.sensor = np.random.default_rng(7).standard_normal(size, dtype=np.float32)  # sensor noise bank


def _scene_shading(scene: Scene, rig: Rig, cfg: ToyConfig) -> dict:
    """Per-scene constants of the ground shading: palette colours, noise tile, fog, sky; the
    ground textures are added per chunk of CHUNK frames as they are first rendered."""
    look = scene.look
    haze = look["haze"].astype(np.float32)
    fog = np.minimum(rig.g_fog * look["fog"] + rig.g_fade, 1)
    tile = 1 + look["tex_amp"] * rig.tile[..., 0] - look["shade_amp"] * rig.tile[..., 1]
    buf = np.empty((len(rig.inv), 3), dtype=np.float32)  # ground part rewritten every frame
    buf[rig.g_level[-1]:] = haze + (look["sky"].astype(np.float32) - haze) * rig.s_mix
    ox, oy = look["tile_offset"]
    return dict(chunks={}, buf=buf,
                colours=np.array([look[k] for k in PALETTE], dtype=np.float32),
                tile=np.roll(tile, (-oy, -ox), (0, 1)).astype(np.float32).ravel(),
                keep=(1 - fog).astype(np.float32), add=(haze * fog[:, None]).astype(np.float32))


def boxes_and_cylinders(scene: Scene, index: int, reach: float):
    """Occluders near the ego at frame `index`, in the ego frame: vehicles within `reach` metres
    as boxes (x, y, yaw, length, width, height, rgb), poles and trees within 0.75 * reach as
    cylinders (x, y, r, height, rgb); farther ones would cover a pixel or two."""
    x, y, yaw = scene.poses[index]
    c, s = math.cos(yaw), math.sin(yaw)
    veh, poles = scene.vehicles[index], scene.poles
    vx, vy = c * (veh[:, 0] - x) + s * (veh[:, 1] - y), -s * (veh[:, 0] - x) + c * (veh[:, 1] - y)
    px, py = c * (poles[:, 0] - x) + s * (poles[:, 1] - y), -s * (poles[:, 0] - x) + c * (poles[:, 1] - y)
    boxes = [(vx[i], vy[i], veh[i, 2] - yaw, *scene.vehicle_dims[i], scene.vehicle_rgb[i])
             for i in np.flatnonzero(np.hypot(vx, vy) < reach)]
    cyls = [(px[i], py[i], *poles[i, 2:], scene.pole_rgb[i])
            for i in np.flatnonzero(np.hypot(px, py) < 0.75 * reach)]
    return boxes, cyls


def _regions(rig: Rig, corners: np.ndarray, ss: int) -> list[list[tuple]]:
    """For each occluder's corner set (M, K, 3) (ego frame), the supersampled pixel rectangles
    (cam, i0, i1, j0, j1) of the cameras it projects into."""
    hs, ws = rig.depth.shape[1:]
    out = [[] for _ in range(len(corners))]
    for cam in range(len(rig.origins)):
        pc = (corners - rig.origins[cam]) @ rig.cam2ego[cam, :3, :3]  # (M, K, 3) camera coordinates
        z = pc[..., 2]
        k = rig.k[cam]
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = k[0, 0] * pc[..., 0] / z + k[0, 2], k[1, 1] * pc[..., 1] / z + k[1, 2]
        front, behind = (z >= 0.1).any(1), (z < 0.1).any(1)  # behind & front: straddles the camera
        j0 = np.where(behind, 0, np.clip(np.floor(u.min(1) * ss), 0, ws)).astype(int)
        j1 = np.where(behind, ws, np.clip(np.ceil(u.max(1) * ss) + 1, 0, ws)).astype(int)
        i0 = np.where(behind, 0, np.clip(np.floor(v.min(1) * ss), 0, hs)).astype(int)
        i1 = np.where(behind, hs, np.clip(np.ceil(v.max(1) * ss) + 1, 0, hs)).astype(int)
        for m in np.flatnonzero(front & (j0 < j1) & (i0 < i1)):
            out[m].append((cam, i0[m], i1[m], j0[m], j1[m]))
    return out


def ray_box(o: np.ndarray, d: np.ndarray, x: float, y: float, yaw: float, length: float, width: float,
            height: float) -> tuple[np.ndarray, np.ndarray, tuple]:
    """Where rays o + t d (origin o (3,), directions d (..., 3), ego frame) enter a box standing on
    the ground: centre (x, y), heading yaw, length x width x height metres (the slab test).

    Returns t (...) (inf where a ray misses, or starts inside or past the box), the face entered
    (...) (0: front/back, 1: sides, 2: top/bottom: the slab entered last) and the directions in the
    box frame (3 arrays (...)), whose signs give that face's outward normal (the cameras' shading).
    """
    cb, sb = math.cos(yaw), math.sin(yaw)
    bounds = ((-length / 2, length / 2), (-width / 2, width / 2), (0.0, height))
    ox, oy = o[0] - x, o[1] - y
    ol = (cb * ox + sb * oy, -sb * ox + cb * oy, o[2])  # ray in the box frame
    dl = (cb * d[..., 0] + sb * d[..., 1], -sb * d[..., 0] + cb * d[..., 1], d[..., 2])
    with np.errstate(divide="ignore", invalid="ignore"):  # slab test, axis by axis
        ts = [((lo - ol[k]) / dl[k], (hi - ol[k]) / dl[k]) for k, (lo, hi) in enumerate(bounds)]
    near = [np.minimum(a, b) for a, b in ts]  # entry into each slab
    t_near = np.maximum(np.maximum(near[0], near[1]), near[2])
    t_far = np.minimum(np.minimum(*(np.maximum(a, b) for a, b in ts[:2])), np.maximum(*ts[2]))
    face = np.where(near[2] == t_near, 2, np.where(near[0] == t_near, 0, 1))
    return np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf), face, dl


def ray_cylinder(o: np.ndarray, d: np.ndarray, x: float, y: float, radius: float,
                 height: float) -> np.ndarray:
    """Where rays o + t d (origin o (3,), directions d (..., 3), ego frame) enter the side of an
    upright cylinder on the ground (axis at (x, y), radius and height metres): t (...), inf where
    a ray misses the side between z = 0 and height, or starts inside it."""
    ox, oy = o[0] - x, o[1] - y
    qa = d[..., 0] ** 2 + d[..., 1] ** 2  # |o + t d - axis|^2 = radius^2, a quadratic in t
    qb = 2 * (ox * d[..., 0] + oy * d[..., 1])
    disc = qb ** 2 - 4 * qa * (ox ** 2 + oy ** 2 - radius ** 2)
    t_hit = (-qb - np.sqrt(np.maximum(disc, 0))) / (2 * np.maximum(qa, 1e-12))
    z = o[2] + t_hit * d[..., 2]
    return np.where((disc > 0) & (t_hit > 0) & (z > 0) & (z < height), t_hit, np.inf)


def _draw_occluders(img: np.ndarray, scene: Scene, rig: Rig, index: int, cfg: ToyConfig) -> None:
    """Vehicles (boxes with a ground shadow) and poles/trees (cylinders) into img (N, hs, ws, 3).

    Each is ray-intersected only inside the pixel rectangle it projects to; a z-buffer keeps the
    nearest hit, so occluders hide the map behind them.
    """
    boxes, cyls = boxes_and_cylinders(scene, index, min(rig.render_range, 40.0))
    if not boxes and not cyls:
        return
    yaw = scene.poses[index, 2]
    c, s = math.cos(yaw), math.sin(yaw)
    sx, sy, sz = scene.look["sun"]
    sun = np.array([c * sx + s * sy, -s * sx + c * sy, sz])  # ego frame
    shift = -sun[:2] / max(np.hypot(*sun[:2]), 1e-6) * min(1.5, 0.5 / max(sun[2], 0.2))  # shadow offset
    depth = rig.depth.copy()
    corners = []
    for bx, by, byaw, length, width, height, _ in boxes:
        cb, sb = math.cos(byaw), math.sin(byaw)
        fx, fy = np.array([1, 1, -1, -1]) * length / 2, np.array([1, -1, -1, 1]) * width / 2
        foot = np.stack([bx + cb * fx - sb * fy, by + sb * fx + cb * fy], axis=1)
        corners.append(np.concatenate([np.c_[foot, np.zeros(4)], np.c_[foot, np.full(4, height)],
                                       np.c_[foot + shift, np.zeros(4)]]))
    for cx, cy, radius, height, _ in cyls:
        corners.append(np.array([[cx + a, cy + b, z] for a in (-radius, radius) for b in (-radius, radius)
                                 for z in (0.0, height)] + [[cx, cy, 0.0]] * 4))
    regions = _regions(rig, np.array(corners)[:, :8], cfg.supersample)  # the box itself
    ground = [0, 1, 2, 3, 8, 9, 10, 11]  # footprint and shadow corners
    shadows = _regions(rig, np.array(corners[:len(boxes)])[:, ground], cfg.supersample) if boxes else []
    for (bx, by, byaw, length, width, _, _), regs in zip(boxes, shadows, strict=True):  # shadows first
        cb, sb = math.cos(byaw), math.sin(byaw)
        for cam, i0, i1, j0, j1 in regs:
            sl = (cam, slice(i0, i1), slice(j0, j1))
            gx, gy = rig.ground_x[sl] - bx - shift[0], rig.ground_y[sl] - by - shift[1]
            inside = np.abs(cb * gx + sb * gy) < length / 2 + 0.2
            inside &= np.abs(-sb * gx + cb * gy) < width / 2 + 0.2
            img[sl][inside] *= 0.55
    for (bx, by, byaw, length, width, height, rgb), regs in zip(boxes, regions, strict=False):
        cb, sb = math.cos(byaw), math.sin(byaw)
        sun_l = (cb * sun[0] + sb * sun[1], -sb * sun[0] + cb * sun[1], sun[2])  # box frame
        for cam, i0, i1, j0, j1 in regs:
            sl = (cam, slice(i0, i1), slice(j0, j1))
            o = rig.origins[cam]
            t_box, face_all, dl = ray_box(o, rig.dirs[sl], bx, by, byaw, length, width, height)
            hit = np.nonzero(t_box < depth[sl])
            if not len(hit[0]):
                continue
            tn, face = t_box[hit], face_all[hit]
            lam = np.choose(face, [-np.sign(dl[0][hit]) * sun_l[0], -np.sign(dl[1][hit]) * sun_l[1],
                                   np.full(len(tn), sun_l[2])])
            col = rgb[None] * (0.45 + 0.55 * np.clip(lam, 0, 1))[:, None]
            z = o[2] + tn * dl[2][hit]
            glass = (face != 2) & (z > 0.55 * height) & (z < 0.9 * height) & (length < 6)
            col[glass] = (0.1, 0.12, 0.15)
            col[z < 0.35] *= 0.25  # wheels and the dark underside
            img[sl][hit] = col
            depth[sl][hit] = tn
    for (cx, cy, radius, height, rgb), regs in zip(cyls, regions[len(boxes):], strict=True):
        for cam, i0, i1, j0, j1 in regs:
            sl = (cam, slice(i0, i1), slice(j0, j1))
            o, d = rig.origins[cam], rig.dirs[sl]
            t_cyl = ray_cylinder(o, d, cx, cy, radius, height)
            hit = np.nonzero(t_cyl < depth[sl])
            if len(hit[0]):
                th = t_cyl[hit]
                ox, oy = o[0] - cx, o[1] - cy
                lam = ((ox + th * d[..., 0][hit]) * sun[0] + (oy + th * d[..., 1][hit]) * sun[1]) / radius
                img[sl][hit] = rgb[None] * (0.45 + 0.55 * np.clip(lam, 0, 1))[:, None]
                depth[sl][hit] = th


def render(scene: Scene, rig: Rig, index: int, cfg: ToyConfig) -> np.ndarray:
    """The camera images (N, 3, H, W) float32 in [0, 1] of frame `index` of a scene."""
    if scene.texture is None:
        scene.texture = _scene_shading(scene, rig, cfg)
    sh, chunk = scene.texture, index // CHUNK
    if chunk not in sh["chunks"]:  # a clip needs only the ground around its own frames
        poses = scene.poses[chunk * CHUNK:(chunk + 1) * CHUNK]
        sh["chunks"][chunk] = ground_texture(scene, cfg, rig.reach, poses)
    x, y, yaw = scene.poses[index]
    c, s = math.cos(yaw), math.sin(yaw)
    gx, gy = c * rig.g_x - s * rig.g_y + x, s * rig.g_x + c * rig.g_y + y  # ground hits, global
    ink = np.empty(len(gx), dtype=np.uint8)
    for lev, level in enumerate(sh["chunks"][chunk]):  # the level that fits the footprint
        a, b = rig.g_level[lev], rig.g_level[lev + 1]
        ink[a:b] = read_ground(level, gx[a:b], gy[a:b], cfg.texel * 2 ** lev)
    col, row = (gx / cfg.texel).astype(np.int32), (gy / cfg.texel).astype(np.int32)
    grain = sh["tile"][(row & (TILE - 1)) * TILE + (col & (TILE - 1))] * sh["keep"]  # world-fixed noise
    buf = sh["buf"]
    buf[:len(gx)] = sh["colours"][ink] * grain[:, None] + sh["add"]
    n, hs, ws, _ = rig.dirs.shape
    img = buf[rig.inv].reshape(n, hs, ws, 3)
    _draw_occluders(img, scene, rig, index, cfg)
    ss, (h, w) = cfg.supersample, rig.image_size
    if ss > 1:
        img = img.reshape(n, h, ss, w, ss, 3).sum(axis=(2, 4)) / (ss * ss)
    rng = np.random.default_rng([scene.seed, index])  # per-frame nuisance, random access safe
    nz = cfg.noise
    gain = scene.look["light"] * (1 + nz * (0.04 * rng.standard_normal() + 0.06 * rng.standard_normal((n, 1))
                                            + 0.02 * rng.standard_normal((n, 3))))  # exposure, per camera
    img = img * (gain[:, None, None].astype(np.float32) * rig.vignette)
    if nz > 0:  # sensor noise: a random window of a fixed normal sequence
        start = int(rng.integers(len(rig.sensor) - img.size))
        img += (0.015 * nz) * rig.sensor[start:start + img.size].reshape(img.shape)
    return np.ascontiguousarray(np.clip(img, 0, 1).transpose(0, 3, 1, 2))
