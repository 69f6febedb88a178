"""Toy world: a procedurally generated road world seen by nuScenes-like cameras, as a FrameSource.

MapExpert (§Experiments) trains and evaluates on nuScenes and Argoverse 2; this project also trains
on a toy world that a laptop CPU can generate on the fly and that returns the same sample schema
(data.py). `ToyWorld` is the FrameSource of one split: scenes come from disjoint seed ranges per
split (our "geographic" split), each scene's road layout, map elements, ego trajectory and
occluders from its seed (toy_scene.py), every frame's images from the camera renderer
(toy_render.py) and, when asked for, its LiDAR sweep (toy_lidar.py). Like the real sources it
takes the run's ROI and image size (ModelConfig); its own settings are `ToyConfig` (toy_scene.py),
with the named presets below. Scenes are generated on access and a few are cached, so any frame
can be read in any order and is the same every time.

`python -m tools.toy_data --preview OUT.png`, `--stats N` and `--bench` show, count and time it.
"""
from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np
import torch

from data import Frame, MapElement, clip_elements
from datasets.toy_config import ToyConfig
from datasets.toy_lidar import Scanner, sweep
from datasets.toy_render import Rig, camera_rig, render
from datasets.toy_scene import Scene, make_scene


class ToyWorld:
    """FrameSource over the toy scenes of one split; scenes are generated from their seeds on
    demand and the last `cfg.cache_scenes` are cached, so `frame(scene, i)` is cheap in a scene.

    roi (x extent, y extent) metres: elements are cut to it; image_size (H, W): every camera
    image. Both are the run's (ModelConfig.roi / image_size), as for the real sources. lidar:
    every frame also carries its LiDAR sweep (Frame.lidar); without it none is computed.
    """

    def __init__(self, cfg: ToyConfig, split: str = "train", *, roi: tuple[float, float],
                 image_size: tuple[int, int], lidar: bool = False):
        self.cfg, self.roi, self.image_size, self.lidar = cfg, tuple(roi), tuple(image_size), lidar
        if split not in ("train", "val"):
            raise ValueError(f"split: must be 'train' or 'val', got {split!r}")
        corner = math.hypot(*self.roi) / 2  # the farthest ROI point from the ego
        self.render_range = max(50.0, corner + 5) if cfg.render_range is None else cfg.render_range
        if self.render_range < corner:
            raise ValueError(f"ToyConfig.render_range: {self.render_range} m does not reach the corners of "
                             f"the ROI {self.roi} (>= {corner:.1f} m, half its diagonal)")
        start, n = (cfg.train_seed, cfg.train_scenes) if split == "train" else (cfg.val_seed, cfg.val_scenes)
        self.split, self.seeds = split, {f"toy_{split}_{s:07d}": s for s in range(start, start + n)}
        k, c2e = camera_rig(cfg, self.image_size)
        self.intrinsics, self.cam2ego = torch.from_numpy(k), torch.from_numpy(c2e)
        self._rig: Rig | None = None  # built on the first render (in each DataLoader worker)
        self._scanner: Scanner | None = None  # built on the first sweep
        self._cache: OrderedDict[str, Scene] = OrderedDict()

    def scenes(self) -> list[tuple[str, int]]:
        return [(name, self.cfg.frames_per_scene) for name in self.seeds]

    def scene(self, name: str) -> Scene:
        """The generated scene (global map, trajectory, occluders) of a scene name, cached."""
        if name not in self.seeds:
            raise KeyError(f"scene: {name!r} is not a {self.split} scene of this ToyWorld")
        if name in self._cache:
            self._cache.move_to_end(name)
        else:
            self._cache[name] = make_scene(self.cfg, self.seeds[name])
            while len(self._cache) > self.cfg.cache_scenes:
                self._cache.popitem(last=False)
        return self._cache[name]

    def ego2global(self, scene: str, index: int) -> np.ndarray:
        """(4, 4) float64 pose of frame `index`."""
        x, y, yaw = self.scene(scene).poses[self._check(index)]
        pose = np.eye(4)
        pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        pose[:2, 3] = x, y
        return pose

    def elements(self, scene: str, index: int) -> list[MapElement]:
        """The map elements of a frame (ego frame, clipped to the ROI), without rendering."""
        sc = self.scene(scene)
        x, y, yaw = sc.poses[self._check(index)]
        r = math.hypot(*self.roi) / 2 + 1
        near = ((sc.bboxes[:, 0] < x + r) & (sc.bboxes[:, 2] > x - r)
                & (sc.bboxes[:, 1] < y + r) & (sc.bboxes[:, 3] > y - r))
        c, s = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, -s], [s, c]])  # ego -> global rotation; p_ego = (p - t) @ rot
        ego = [MapElement(e.cls, (e.points - (x, y)) @ rot, e.closed, e.instance_id)
               for e in (sc.elements[i] for i in np.flatnonzero(near))]
        return clip_elements(ego, self.roi)

    def frame(self, scene: str, index: int) -> Frame:
        sc = self.scene(scene)
        if self._rig is None:
            self._rig = Rig(self.cfg, self.image_size, self.render_range)
        images = render(sc, self._rig, self._check(index), self.cfg)
        return Frame(images=torch.from_numpy(images), intrinsics=self.intrinsics.clone(),
                     cam2ego=self.cam2ego.clone(), ego2global=torch.from_numpy(self.ego2global(scene, index)),
                     scene=scene, frame=index, timestamp=index * self.cfg.frame_dt,
                     elements=self.elements(scene, index),
                     lidar=self.sweep(scene, index) if self.lidar else None)

    def sweep(self, scene: str, index: int) -> torch.Tensor:
        """The LiDAR sweep of a frame (toy_lidar.py): (P, 4) float32 x, y, z ego metres, intensity
        in [0, 1], out to cfg.lidar_range (None: the render range)."""
        if self._scanner is None:
            reach = self.render_range if self.cfg.lidar_range is None else self.cfg.lidar_range
            self._scanner = Scanner(self.cfg, reach)
        return torch.from_numpy(sweep(self.scene(scene), self._scanner, self._check(index), self.cfg))

    def _check(self, index: int) -> int:
        if not 0 <= index < self.cfg.frames_per_scene:
            raise IndexError(f"index: frame {index} outside 0..{self.cfg.frames_per_scene - 1}")
        return index
