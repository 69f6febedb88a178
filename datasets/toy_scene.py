"""Toy world, scenes: a road layout per seed, its map elements, the ego trajectory, the occluders.

A scene is generated from its seed alone (`make_scene`), in the global frame: a main road (a smooth
curve, straight around its junctions) with 0-2 junctions whose straight arms are joined to it by
circular kerb corners, ped crossings at the junctions and mid-block, maybe a median island, dashed
or solid dividers and kerb boundaries (maybe irregular, maybe with parking bays). The ego drives a
right lane of the main road at a varying speed (or waits at a light), maybe changing lanes or
turning into an arm. Vehicles (a lead car, traffic, parked cars, queues on the arms) and poles and
trees on the verges occlude the cameras. Besides the map elements, a scene keeps what the renderer
draws on the ground (toy_render.py) and the colours and lighting it draws with.

Closed elements (ped crossings, islands, medians) store their ring explicitly closed:
`points[0] == points[-1]`, as data.py's schema asks. Instance ids number the elements of a
scene, so an element keeps its id in every frame. The occluders are drawn last from the
generator, so their number never changes the map.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from data import MapElement
from datasets.toy_config import TILE, ToyConfig

# ----------------------------------------------------------------------------------------------
# Geometry helpers: road reference lines, arc-length grids, kerb-corner fillets
# ----------------------------------------------------------------------------------------------

def _left(v: np.ndarray) -> np.ndarray:
    """Rotate 2-D vectors (..., 2) by +90 degrees (the left normal of a direction)."""
    return np.stack([-v[..., 1], v[..., 0]], axis=-1)


def _unit(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


class _Line:
    """A road's reference line, parametrised by arc length s: position and left normal at any s."""

    def __init__(self, pts: np.ndarray):
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9])
        self.p = pts = pts[keep]  # (M, 2), no repeated points
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        self.length = float(self.s[-1])
        t = np.gradient(pts, self.s, axis=0)
        self.t = t / np.linalg.norm(t, axis=1, keepdims=True)  # (M, 2) unit tangents

    def at(self, s) -> tuple[np.ndarray, np.ndarray]:
        """Positions (..., 2) and unit tangents (..., 2) at arc lengths s (...)."""
        s = np.asarray(s, dtype=np.float64)
        p = np.stack([np.interp(s, self.s, self.p[:, k]) for k in range(2)], axis=-1)
        t = np.stack([np.interp(s, self.s, self.t[:, k]) for k in range(2)], axis=-1)
        return p, t / np.linalg.norm(t, axis=-1, keepdims=True)

    def offset(self, s, d) -> np.ndarray:
        """Points (..., 2) at arc lengths s (...) and lateral offsets d (left positive)."""
        p, t = self.at(s)
        return p + _left(t) * np.asarray(d, dtype=np.float64)[..., None]


def _grid(s0: float, s1: float, step: float = 1.0, extra=()) -> np.ndarray:
    """Sorted arc lengths from s0 to s1 every `step`, plus the `extra` knots inside."""
    extra = np.asarray(extra, dtype=np.float64)
    s = np.concatenate([np.linspace(s0, s1, max(2, int(math.ceil(abs(s1 - s0) / step)) + 1)),
                        extra[(extra > min(s0, s1)) & (extra < max(s0, s1))]])
    return np.sort(s) if s1 >= s0 else -np.sort(-s)


def _fillet(pa, ua, pb, ub, r: float):
    """Circular arc of radius r joining line A (point pa, direction ua) to line B (pb, ub).

    Travelling along ua, the path turns onto ub. Returns (arc points (K, 2) from the tangent
    point on A to the one on B, signed distance of the A tangent point from pa along ua,
    signed distance of the B tangent point from pb along ub).
    """
    alpha, beta = np.linalg.solve(np.stack([ua, -ub], axis=1), pb - pa)  # intersection X
    phi = math.atan2(ua[0] * ub[1] - ua[1] * ub[0], ua @ ub)  # signed turn angle
    tl = r * math.tan(abs(phi) / 2)  # tangent length
    ta = pa + (alpha - tl) * ua
    centre = ta + math.copysign(r, phi) * _left(ua)
    a0 = math.atan2(*(ta - centre)[::-1])
    ang = a0 + np.linspace(0.0, phi, max(3, int(abs(phi) * r / 0.5) + 1))
    return centre + r * np.stack([np.cos(ang), np.sin(ang)], axis=1), alpha - tl, beta + tl


def _intervals_minus(lo: float, hi: float, gaps: list[tuple[float, float]], min_len: float):
    """[lo, hi] with the `gaps` removed, as intervals at least min_len long."""
    out, cur = [], lo
    for a, b in sorted(gaps):
        if a > cur:
            out.append((cur, min(a, hi)))
        cur = max(cur, b)
    out.append((cur, hi))
    return [(a, b) for a, b in out if b - a >= min_len]


# ----------------------------------------------------------------------------------------------
# The scene: road layout, map elements, ego trajectory, occluders (all in the global frame)
# ----------------------------------------------------------------------------------------------

@dataclass
class Scene:
    """One generated scene: global-frame map, trajectory, occluders, and how the ground looks."""
    seed: int
    elements: list[MapElement]  # global frame
    bboxes: np.ndarray  # (E, 4) min x, min y, max x, max y of every element
    poses: np.ndarray  # (F, 3) ego x, y, yaw per frame
    vehicles: np.ndarray  # (F, V, 3) x, y, yaw of every vehicle per frame
    vehicle_dims: np.ndarray  # (V, 3) length, width, height
    vehicle_rgb: np.ndarray  # (V, 3)
    poles: np.ndarray  # (K, 4) x, y, radius, height
    pole_rgb: np.ndarray  # (K, 3)
    drawing: dict  # ground drawing lists: drivable ring, kerbs, islands, paint lines, zebra quads
    look: dict  # colours and lighting of the scene
    texture: dict | None = None  # ground texture and shading constants, built on the first render
    lidar_ground: dict | None = None  # chunk -> the LiDAR's ground raster, built on the first sweep


class _SceneBuilder:
    """Builds one scene from a seed's generator. Right-hand traffic; the ego drives a right lane
    of the main road, maybe changing lanes or turning into a junction arm.

    The main road is a smooth curve (piecewise-constant curvature, smoothed) that is straight
    around each junction; junction arms are straight. Boundaries follow the kerbs: each side of
    the main road is one chain that rounds the junction corners (fillets) into the arms, so a
    boundary element runs main edge -> corner -> arm edge. Dividers stop at junction boxes and
    crossings; a median island is a closed boundary. `build` returns None for a layout that
    fails a sanity check (the road or an arm runs over itself); the caller draws again.
    """

    def __init__(self, cfg: ToyConfig, seed: int, rng: np.random.Generator):
        self.cfg, self.seed, self.rng, self.noise = cfg, seed, rng, cfg.noise
        self.elements: list[MapElement] = []
        self.draw = dict(kerbs=[], islands=[], paint=[], zebras=[], drivable=None)

    def build(self) -> Scene | None:
        self.look = self.palette()
        self.plan()
        if not self.layout():
            return None
        self.crossings()
        self.median()
        self.dividers()
        self.boundaries()
        poses = self.trajectory()
        vehicles, dims, vrgb = self.vehicles()  # occluders last: their number never changes the map
        poles, prgb = self.poles()
        bboxes = np.array([np.concatenate([e.points.min(0), e.points.max(0)]) for e in self.elements])
        return Scene(self.seed, self.elements, bboxes, poses, vehicles, dims, vrgb, poles, prgb,
                     self.draw, self.look)

    # --- helpers -------------------------------------------------------------------------------
    def add(self, cls: int, pts: np.ndarray, closed: bool = False) -> None:
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9])
        self.elements.append(MapElement(cls, pts[keep], closed, len(self.elements)))

    def vary(self, mean, spread) -> np.ndarray:
        """A scene colour: mean plus noise-scaled uniform spread (the mean when noise = 0)."""
        u = self.rng.uniform(-1, 1, np.shape(mean))  # drawn always, so noise never changes the map
        return np.clip(np.asarray(mean) + self.noise * u * spread, 0, 1)

    def palette(self) -> dict:
        rng, nz = self.rng, self.noise
        verges = [(0.27, 0.38, 0.17), (0.45, 0.39, 0.30), (0.56, 0.56, 0.54)]  # grass, dirt, sidewalk
        kinds = rng.integers(3, size=2) * (nz > 0)  # verge, island fill: grass when clean
        grey = 0.33 + nz * rng.uniform(-0.09, 0.09)
        sun, elev = rng.uniform(0, 2 * np.pi), math.radians(rng.uniform(25, 70))
        return dict(
            asphalt=self.vary([grey] * 3, 0.015), verge=self.vary(verges[kinds[0]], 0.06),
            kerb=self.vary([0.68] * 3, 0.05), island=self.vary(verges[kinds[1]], 0.05),
            white=self.vary([0.92] * 3, 0.04), yellow=self.vary([0.88, 0.72, 0.2], 0.05),
            sky=self.vary([0.62, 0.72, 0.86], 0.08), haze=self.vary([0.76, 0.78, 0.8], 0.06),
            light=np.clip(1 + nz * rng.uniform(-0.25, 0.2) + nz * rng.uniform(-0.04, 0.04, 3), 0.3, 2),
            sun=np.array([math.cos(sun) * math.cos(elev), math.sin(sun) * math.cos(elev), math.sin(elev)]),
            tex_amp=0.08 * nz * rng.uniform(0.5, 1.5), shade_amp=nz * rng.uniform(0.0, 0.45),
            fog=nz * rng.uniform(0.1, 0.6), tile_offset=rng.integers(0, TILE, 2))

    def cross_section(self, lanes_choice, two_way: bool) -> dict:
        """Lanes (lateral centre, direction), dividers (offset, is_centre) and edges of a road."""
        rng = self.rng
        w = rng.uniform(3.0, 3.7)
        n = int(rng.choice(lanes_choice[0], p=lanes_choice[1]))
        n_back = (n if rng.random() < 0.8 else max(1, n - 1)) if two_way else 0
        buffer = rng.uniform(1.5, 3.0) if two_way and rng.random() < 0.3 else 0.0  # room for a median
        if two_way:
            lanes = [(-buffer / 2 - (j + 0.5) * w, 1) for j in range(n)]
            lanes += [(buffer / 2 + (j + 0.5) * w, -1) for j in range(n_back)]
        else:
            lanes = [((n / 2 - j - 0.5) * w, 1) for j in range(n)]
        lanes.sort()
        dividers = [(0.0 if da != db else (a + b) / 2, da != db)
                    for (a, da), (b, db) in zip(lanes[:-1], lanes[1:], strict=True)]
        if n == 1 and n_back == 1 and rng.random() < 0.15:
            dividers = []  # an unmarked small road
        shoulder = [rng.uniform(2.0, 2.6) if rng.random() < 0.35 else rng.uniform(0.0, 0.5) for _ in range(2)]
        edges = (lanes[0][0] - w / 2 - shoulder[0], lanes[-1][0] + w / 2 + shoulder[1])  # right, left
        return dict(lanes=lanes, dividers=dividers, edges=edges, buffer=buffer, shoulder=shoulder)

    def divider(self, line: _Line, d: float, s0: float, s1: float, style) -> None:
        """A divider element along `line` at offset d over [s0, s1], and its (dashed) paint."""
        self.add(1, line.offset(_grid(s0, s1), d))
        colour, width, dash = style
        spans = [(s0, s1)]
        if dash is not None:
            length, period, phase = dash
            k = np.arange(math.floor((s0 - phase) / period), math.ceil((s1 - phase) / period) + 1)
            spans = [(max(a, s0), min(a + length, s1)) for a in phase + k * period]
        grids = [_grid(a, b) for a, b in spans if b - a > 0.3]
        if grids:  # one offset call for all dashes
            pts = line.offset(np.concatenate(grids), d)
            for dash_pts in np.split(pts, np.cumsum([len(g) for g in grids])[:-1]):
                self.draw["paint"].append((dash_pts, colour, width))

    def divider_style(self, centre: bool):
        """(palette colour, width metres, dash (length, period, phase) or None for solid)."""
        rng = self.rng
        if centre:
            choice = int(rng.choice(4, p=[0.45, 0.15, 0.15, 0.25]))
            colour, dashed = [("yellow", False), ("yellow", True), ("white", False), ("white", True)][choice]
            width = rng.uniform(0.3, 0.4)  # wider than real paint (0.1-0.2 m): the toy images are small
        else:
            colour, dashed, width = "white", rng.random() < 0.85, rng.uniform(0.25, 0.32)
        dash = (rng.uniform(2.0, 3.5), rng.uniform(6.0, 10.0), rng.uniform(0, 10)) if dashed else None
        return colour, width, dash

    def crossing(self, line: _Line, s0: float, s1: float, d0: float, d1: float) -> None:
        """A rectangular ped crossing over [s0, s1] x [d0, d1] of `line`, with zebra stripes."""
        self.add(0, line.offset(np.array([s0, s1, s1, s0, s0]), np.array([d0, d0, d1, d1, d0])), closed=True)
        period = self.rng.uniform(0.9, 1.2)
        a = np.arange(d0 + 0.3, d1 - 0.3 - period / 2, period)[:, None]  # stripe sides across the road
        b = a + period / 2
        quads = line.offset(np.tile([s0, s1, s1, s0], (len(a), 1)), np.concatenate([a, a, b, b], axis=1))
        self.draw["zebras"] += list(quads)  # (4, 2) each

    # --- the steps -----------------------------------------------------------------------------
    def plan(self) -> None:
        """Ego speeds, main road cross-section and length, junction positions and arm angles."""
        cfg, rng = self.cfg, self.rng
        self.t = np.arange(cfg.frames_per_scene) * cfg.frame_dt
        if rng.random() < 0.05:  # waiting at a light
            v = np.zeros_like(self.t)
        else:
            period, phase = rng.uniform(8, 30), rng.uniform(0, 2 * np.pi)
            v = rng.uniform(0.3, 1.0) * cfg.max_speed
            v = np.clip(v * (1 + 0.25 * np.sin(2 * np.pi * self.t / period + phase)), 0.0, cfg.max_speed)
        travel = np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) / 2 * cfg.frame_dt)])
        self.s_start = 70.0  # the ego starts this far along the main road
        self.s_ego, self.dist = self.s_start + travel, float(travel[-1])
        self.length = self.s_start + self.dist + 80.0
        self.main = self.cross_section(([1, 2, 3], [0.25, 0.5, 0.25]), two_way=rng.random() > 0.1)
        n_j = int(rng.choice(3, p=[0.2, 0.45, 0.35]))
        self.turn = n_j > 0 and self.dist > 40 and rng.random() < 0.35  # the ego turns at junction 0
        sj = [rng.uniform(self.s_start + 20, self.s_start + self.dist - 15)] if self.turn else []
        for _ in range(30):
            s = rng.uniform(self.s_start - 25, self.s_start + self.dist + 25)
            if len(sj) < n_j and all(abs(s - o) > 70 for o in sj):
                sj.append(s)
        self.theta = {1: math.radians(rng.uniform(65, 115)), -1: -math.radians(rng.uniform(65, 115))}
        self.junctions = [dict(s=s, sides=[[1, -1], [1], [-1]][int(rng.choice(3, p=[0.5, 0.25, 0.25]))],
                               r=rng.uniform(4, 9)) for s in sj]  # r: kerb corner radius
        self.turn_side = int(rng.choice(self.junctions[0]["sides"])) if self.turn else 0

    def centreline(self) -> _Line | None:
        """Main road: straights and arcs (curvature smoothed over 15 m), straight for 40 m around
        every junction; None if the road comes back near itself."""
        rng, n = self.rng, int(self.length) + 1
        kappa, i = np.zeros(n), 0
        while i < n:
            if rng.random() < 0.45:
                m, k = rng.uniform(20, 100), 0.0
            else:
                r = rng.uniform(40, 250)
                m, k = r * math.radians(rng.uniform(10, 60)), rng.choice([-1.0, 1.0]) / r
            kappa[i:i + int(m)] = k
            i += max(int(m), 1)
        kappa = np.convolve(kappa, np.ones(15) / 15, mode="same")
        s = np.arange(n, dtype=np.float64)
        for j in self.junctions:
            kappa[np.abs(s - j["s"]) <= 40] = 0.0
        heading = rng.uniform(0, 2 * np.pi) + np.concatenate([[0.0], np.cumsum(kappa[:-1])])
        steps = np.stack([np.cos(heading), np.sin(heading)], axis=1)
        pts = rng.uniform(-500, 500, 2) + np.concatenate([[[0.0, 0.0]], np.cumsum(steps[:-1], axis=0)])
        sub, ss = pts[::4], s[::4]
        near = np.linalg.norm(sub[:, None] - sub[None], axis=-1) < 45
        return None if (near & (np.abs(ss[:, None] - ss[None]) > 60)).any() else _Line(pts)

    def layout(self) -> bool:
        """Main road line, junction arms and their kerb-corner fillets; False if arms collide."""
        self.line = line = self.centreline()
        if line is None:
            return False
        arms = []
        for ji, j in enumerate(self.junctions):
            centre, u = line.at(j["s"])
            j["g"], j["corners"] = 0.0, {}  # g: half length of the junction box along the main road
            for side in j["sides"]:
                a = _unit(math.atan2(u[1], u[0]) + self.theta[side])
                sec = self.cross_section(([1, 2], [0.6, 0.4]), two_way=True)
                ego_arm = ji == 0 and self.turn and side == self.turn_side
                arm_length = 75.0 + (self.s_start + self.dist - j["s"]) * ego_arm  # room for the ego
                arm = _Line(np.stack([centre, centre + a * arm_length]))
                d_edge = self.main["edges"][side > 0]
                d_near, d_far = sec["edges"][side > 0], sec["edges"][side < 0]  # arm edges facing -s, +s
                main_edge = centre + _left(u) * d_edge
                near, far = centre + _left(a) * d_near, centre + _left(a) * d_far
                arc_b, al_b, be_b = _fillet(main_edge, u, near, a, j["r"])  # main edge -> out along the arm
                arc_a, al_a, be_a = _fillet(far, -a, main_edge, u, j["r"])  # in along the arm -> main edge
                j["g"] = max(j["g"], -al_b, be_a)
                j["corners"][side] = dict(arm=arm, sec=sec, a=a, d_near=d_near, d_far=d_far,
                                          g=max(be_b, -al_a),  # half length of the box along the arm
                                          before=(j["s"] + al_b, arc_b, be_b),  # main s, arc, arm s
                                          after=(-al_a, arc_a, j["s"] + be_a))  # arm s, arc, main s
                arms.append((ji, arm, sec))
        for ji, arm, sec in arms:  # arms must not run over the main road or another arm
            half = max(np.abs(sec["edges"])) + max(np.abs(self.main["edges"])) + 5
            rel = line.p[np.abs(line.s - self.junctions[ji]["s"]) > 45] - arm.p[0]
            along, lat = rel @ arm.t[0], rel @ _left(arm.t[0])
            if ((along > -5) & (along < arm.length + 5) & (np.abs(lat) < half)).any():
                return False
            pa = arm.at(np.arange(0, arm.length, 2.0))[0]
            for jj, other, _ in arms:
                pb = other.at(np.arange(0, other.length, 2.0))[0]
                if jj != ji and (np.linalg.norm(pa[:, None] - pb[None], axis=-1) < 2 * half).any():
                    return False
        return True

    def crossings(self) -> None:
        """Ped crossings just outside junction boxes and mid-block; `gaps` are the main-road
        intervals where dividers stop and kerbs stay straight."""
        rng, line, (d_r, d_l) = self.rng, self.line, self.main["edges"]
        self.gaps = []
        for j in self.junctions:
            cw = rng.uniform(3.0, 5.0)
            lo, hi = j["s"] - j["g"] - 1, j["s"] + j["g"] + 1
            if rng.random() < 0.65:
                self.crossing(line, lo - cw, lo, d_r, d_l)
                lo -= cw + 1
            if rng.random() < 0.65:
                self.crossing(line, hi, hi + cw, d_r, d_l)
                hi += cw + 1
            self.gaps.append((lo, hi))
            for c in j["corners"].values():
                c["start"] = c["g"] + 1  # where the arm's dividers start
                if rng.random() < 0.65:
                    self.crossing(c["arm"], c["start"], c["start"] + cw, *c["sec"]["edges"])
                    c["start"] += cw + 1
        for _ in range(rng.poisson(self.length / 120)):
            cw, s = rng.uniform(3.0, 5.0), rng.uniform(20, self.length - 25)
            if all(b < s - 15 or a > s + cw + 15 for a, b in self.gaps):
                self.crossing(line, s, s + cw, d_r, d_l)
                self.gaps.append((s - 1, s + cw + 1))

    def median(self) -> None:
        """Maybe a median island (closed boundary) in the central buffer of a two-way road."""
        rng, line, self.centre_gaps = self.rng, self.line, []
        if self.main["buffer"] <= 0 or rng.random() > 0.7:
            return
        for _ in range(10):
            m0 = rng.uniform(self.s_start - 20, self.s_start + self.dist + 10)
            m1 = m0 + rng.uniform(20, 60)
            if all(b < m0 - 8 or a > m1 + 8 for a, b in self.gaps):
                half, nose = self.main["buffer"] / 2 - 0.2, min(4.0, (m1 - m0) / 4)
                s = _grid(m0 + nose, m1 - nose)
                ring = np.concatenate([line.offset([m0], [0.0]), line.offset(s, np.full_like(s, -half)),
                                       line.offset([m1], [0.0]), line.offset(s[::-1], np.full_like(s, half)),
                                       line.offset([m0], [0.0])])
                self.add(2, ring, closed=True)
                self.draw["islands"].append(ring)
                self.centre_gaps.append((m0 - 2, m1 + 2))
                return

    def dividers(self) -> None:
        """Main road dividers (gapped at junctions, crossings, the median), then the arms'."""
        for d, is_centre in self.main["dividers"]:
            style = self.divider_style(is_centre)
            gaps = self.gaps + (self.centre_gaps if is_centre else [])
            for a, b in _intervals_minus(0, self.length, gaps, 4.0):
                self.divider(self.line, d, a, b, style)
        for j in self.junctions:
            for c in j["corners"].values():
                for d, is_centre in c["sec"]["dividers"]:
                    self.divider(c["arm"], d, c["start"], c["arm"].length, self.divider_style(is_centre))

    def jag(self):
        """Outward kerb offset of one main-road side: maybe an irregular kerb, maybe parking bays.

        Returns (knots to sample at, profile(s) -> outward offset, bays as (s0, s1) intervals);
        zero near the gaps (junctions, crossings), where kerbs stay straight.
        """
        rng = self.rng
        quiet = [(a - 5, b + 5) for a, b in self.gaps]
        zig_s = np.arange(0, self.length, rng.uniform(3, 6)) if rng.random() < 0.3 else np.zeros(0)
        zig_v = rng.uniform(-0.35, 0.35, len(zig_s))
        bay_s, bay_v, bays = [], [], []
        for a, b in _intervals_minus(0, self.length, quiet, 1.0):
            if b - a > 30 and rng.random() < 0.35:  # a parking bay: an outward step with ramps
                b0 = rng.uniform(a + 3, b - 25)
                b1 = min(b - 3, b0 + rng.uniform(12, 40))
                depth, ramp = rng.uniform(2.0, 2.6), rng.uniform(2, 4)
                bays.append((b0, b1))
                bay_s += [b0, b0 + ramp, b1 - ramp, b1]
                bay_v += [0.0, depth, depth, 0.0]
        for a, b in quiet + bays:
            zig_v[(zig_s > a) & (zig_s < b)] = 0.0
        knots = [(k, v) for k, v in ((zig_s, zig_v), (np.array(bay_s), np.array(bay_v))) if len(k)]

        def profile(s):
            return sum((np.interp(s, k, v, left=0.0, right=0.0) for k, v in knots), np.zeros_like(s))
        return np.concatenate([zig_s, bay_s]), profile, bays

    def boundaries(self) -> None:
        """One kerb chain per side: main edge -> corner -> arm edge, arm edge -> corner -> ... The
        drivable area is the polygon of the left chain and the reversed right chain."""
        line, chains = self.line, {}
        self.edge_fns, self.bays = {}, {}  # side -> kerb offset of the main road at s; parking bays
        for side in (1, -1):
            knots, prof, self.bays[side] = self.jag()
            d0 = self.main["edges"][side > 0]
            self.edge_fns[side] = edge = (lambda s, d0=d0, prof=prof, side=side: d0 + side * prof(s))

            def main_edge(a, b, knots=knots, edge=edge):
                s = _grid(a, b, 1.0, knots)
                return line.offset(s, edge(s))
            pieces, cur, s_prev = [], [], 0.0
            for j in sorted(self.junctions, key=lambda j: j["s"]):
                if side in j["corners"]:
                    c = j["corners"][side]
                    arm = c["arm"]
                    (s_b, arc_b, out0), (in1, arc_a, s_a) = c["before"], c["after"]
                    cur += [main_edge(s_prev, s_b), arc_b, arm.offset(_grid(out0, arm.length), c["d_near"])]
                    pieces.append(np.concatenate(cur))
                    cur, s_prev = [arm.offset(_grid(arm.length, in1), c["d_far"]), arc_a], s_a
            pieces.append(np.concatenate(cur + [main_edge(s_prev, self.length)]))
            for p in pieces:
                self.add(2, p)
                self.draw["kerbs"].append(p)
            chains[side] = np.concatenate(pieces)
        self.draw["drivable"] = np.concatenate([chains[1], chains[-1][::-1]])

    def trajectory(self) -> np.ndarray:
        """Ego poses (F, 3): a right lane of the main road, maybe a lane change (smoothstep over
        30 m) or a turn into an arm (a circular arc), with a slight lateral sway."""
        rng, line = self.rng, self.line
        fwd = [d for d, direction in self.main["lanes"] if direction > 0]
        k = int(rng.integers(len(fwd)))
        d_e, d_t, s_lc = fwd[k], fwd[k], 0.0
        if not self.turn and len(fwd) > 1 and rng.random() < 0.3:
            d_t = fwd[k + 1] if k + 1 < len(fwd) else fwd[k - 1]
            s_lc = rng.uniform(self.s_start, self.s_start + max(self.dist - 30, 1))
        self.ego_lanes = (d_e, d_t)
        if self.turn:
            j = self.junctions[0]
            c = j["corners"][self.turn_side]
            d_a = float(rng.choice([d for d, direction in c["sec"]["lanes"] if direction > 0]))
            centre, u = line.at(j["s"])
            radius = rng.uniform(9, 14) if self.turn_side > 0 else rng.uniform(5, 9)
            arc, al, be = _fillet(centre + _left(u) * d_e, u, centre + _left(c["a"]) * d_a, c["a"], radius)
            path = np.concatenate([line.offset(_grid(0, j["s"] + al), d_e), arc,
                                   c["arm"].offset(_grid(be, c["arm"].length), d_a)])
        else:
            s = _grid(0, self.length)
            x = np.clip((s - s_lc) / 30, 0, 1)
            path = line.offset(s, d_e + (d_t - d_e) * x * x * (3 - 2 * x))
        self.ego = _Line(path)
        amp, wavelength = rng.uniform(0, 0.2), rng.uniform(20, 60)
        return _poses(self.ego, self.s_ego, lambda s: amp * np.sin(2 * np.pi * s / wavelength))

    def vehicles(self):
        """Vehicle poses (F, V, 3), sizes (V, 3) and colours (V, 3): a lead vehicle on the ego's
        path, traffic in the other lanes, cars parked on wide shoulders and in bays, queues on
        the arms' inbound lanes."""
        rng, occ, line, t = self.rng, self.cfg.occluders, self.line, self.t
        tracks, dims = [], []

        def car():
            if rng.random() < 0.1:  # truck or bus
                return rng.uniform(7, 11), rng.uniform(2.4, 2.6), rng.uniform(2.8, 3.4)
            return rng.uniform(3.8, 5.0), rng.uniform(1.7, 2.0), rng.uniform(1.4, 1.9)
        if occ > 0:
            if rng.random() < 0.45 * min(occ, 1.0):  # keeps its gap on the ego's path
                tracks.append(_poses(self.ego, self.s_ego + rng.uniform(10, 25)))
                dims.append(car())
            for d, direction in self.main["lanes"]:
                if d not in self.ego_lanes:
                    for _ in range(rng.poisson(self.length / 90 * occ)):
                        s = rng.uniform(0, self.length) + direction * rng.uniform(2, 12) * t
                        s = np.clip(s, 0, self.length)
                        tracks.append(_poses(line, s, lambda s, d=d: d + 0 * s, back=direction < 0))
                        dims.append(car())
            for side in (1, -1):
                wide = self.main["shoulder"][side > 0] > 2
                spots = list(rng.uniform(0, self.length, rng.poisson(self.length / 30 * occ))) if wide else []
                for b0, b1 in self.bays[side]:
                    bay = np.arange(b0 + 4, b1 - 3, rng.uniform(5.5, 8))
                    spots += [s for s in bay if rng.random() < 0.6 * occ]
                for s in spots:
                    if all(not (a - 3 < s < b + 3) for a, b in self.gaps):
                        def kerbside(s, side=side):
                            return self.edge_fns[side](s) - side * 1.1
                        tracks.append(_poses(line, np.full(len(t), s), kerbside))
                        dims.append(car())
            for j in self.junctions:
                for c in j["corners"].values():
                    for d, direction in c["sec"]["lanes"]:
                        for q in range(rng.poisson(0.6 * occ) if direction < 0 else 0):
                            s = np.full(len(t), c["start"] + 2 + 7 * q)
                            if s[0] < c["arm"].length:
                                tracks.append(_poses(c["arm"], s, lambda s, d=d: d + 0 * s, back=True))
                                dims.append(car())
        body = np.array([(0.9, 0.9, 0.9), (0.1, 0.1, 0.12), (0.5, 0.5, 0.52), (0.7, 0.72, 0.75),
                         (0.65, 0.1, 0.1), (0.15, 0.25, 0.55)])  # white, black, grey, silver, red, blue
        rgb = body[rng.integers(len(body), size=len(dims))] + rng.uniform(-0.05, 0.05, (len(dims), 3))
        vehicles = np.stack(tracks, axis=1) if tracks else np.zeros((len(t), 0, 3))
        return vehicles, np.array(dims).reshape(-1, 3), np.clip(rgb, 0, 1).reshape(-1, 3)

    def poles(self):
        """Poles and trees (K, 4) x, y, radius, height, and colours (K, 3), along the verges."""
        rng, occ, pts = self.rng, self.cfg.occluders, []
        if occ > 0:
            roads = [(self.line, self.edge_fns[1], self.edge_fns[-1], 0.0, self.line.length)]
            for j in self.junctions:
                for c in j["corners"].values():
                    (r, l), arm = c["sec"]["edges"], c["arm"]
                    roads.append((arm, lambda s, e=l: np.full_like(s, e), lambda s, e=r: np.full_like(s, e),
                                  c["start"], arm.length))
            for ln, left, right, s0, s1 in roads:
                for side, edge in ((1, left), (-1, right)):
                    s = np.arange(s0 + rng.uniform(0, 20), s1, rng.uniform(20, 50) / occ)
                    if len(s):
                        pts += [q for q in ln.offset(s, edge(s) + side * rng.uniform(0.8, 2.5, len(s)))
                                if self.off_road(q)]
        k = len(pts)
        tree = rng.random(k) < 0.4
        poles = np.zeros((k, 4))
        if k:
            poles[:, :2] = pts
            poles[:, 2] = np.where(tree, rng.uniform(0.2, 0.4, k), rng.uniform(0.08, 0.15, k))
            poles[:, 3] = np.where(tree, rng.uniform(3, 6, k), rng.uniform(4, 8, k))
        rgb = np.where(tree[:, None], [0.35, 0.25, 0.15], [0.55, 0.56, 0.58])  # bark brown, metal grey
        rgb = rgb + rng.uniform(-0.05, 0.05, (k, 3))
        return poles, np.clip(rgb, 0, 1).reshape(-1, 3)

    def off_road(self, q: np.ndarray) -> bool:
        """Whether a point (2,) is clear of the main road, the junction boxes and every arm."""
        line = self.line
        i = int(np.argmin(np.linalg.norm(line.p - q, axis=1)))
        s, lat = line.s[i], (q - line.p[i]) @ _left(line.t[i])
        if self.edge_fns[-1](s) - 0.3 < lat < self.edge_fns[1](s) + 0.3:
            return False
        for j in self.junctions:
            if abs(s - j["s"]) < j["g"] + 3:
                return False
            for c in j["corners"].values():
                rel = q - c["arm"].p[0]
                width = max(np.abs(c["sec"]["edges"])) + 0.5
                if -1 < rel @ c["a"] < c["arm"].length and abs(rel @ _left(c["a"])) < width:
                    return False
        return True


def _poses(line: _Line, s: np.ndarray, d=lambda s: 0.0 * s, back: bool = False) -> np.ndarray:
    """Poses (..., 3) x, y, yaw at arc lengths s (...) of a line, at lateral offset d(s); the yaw
    follows the offset path (reversed for traffic driving the other way)."""
    p, q = line.offset(s, d(s)), line.offset(s + 0.5, d(s + 0.5))
    yaw = np.arctan2(q[..., 1] - p[..., 1], q[..., 0] - p[..., 0]) + (np.pi if back else 0.0)
    return np.concatenate([p, yaw[..., None]], axis=-1)


def make_scene(cfg: ToyConfig, seed: int) -> Scene:
    """The scene of a seed: layouts are drawn from the seed's generator until one is valid."""
    rng = np.random.default_rng(seed)
    for _ in range(200):
        scene = _SceneBuilder(cfg, seed, rng).build()
        if scene is not None:
            return scene
    raise RuntimeError(f"seed {seed}: no valid road layout in 200 draws")
