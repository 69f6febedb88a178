"""MapExpert, the whole model of the paper's Figure 1: surround images in, vectorised map elements
out, frame after frame.

Paper: "MapExpert", section "Architecture Overview" and the implementation details ("We follow
the majority of the settings from MapTracker"). One frame:

    images (B, N, 3, H, W) --ResNet + FPN (backbone.py)--> multi-scale image features
        --BEVFormer encoder (bev_encoder.py), BEV queries initialised from the aligned previous BEV-->
    BEV F_t (B, C, bev_h, bev_w) (or from a LiDAR sweep, or both fused: model.modality, lidar.py)
        --temporal fusion (lwmd.py: none | stack | concat | LWMD)--> C_t
        --sparse expert tracking decoder (decoder.py), TQ(t) = [tracks of t-1, fresh queries]-->
    per layer: class logits (B, Q, 3) and polylines (B, Q, 20, 2); plus the slice branch and the
    BEV segmentation head (auxiliary loss), the router outputs, and the state for frame t+1.

A scene change (a sample's scene differs from the state's) resets that sample's fusion memory,
BEV query initialisation and tracks; the other samples keep theirs.

`python -m tools.model_summary --preset toy` prints the parameters (total vs active) per
component; `--bench` adds the inference frames per second, batch 1.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor, nn

import levers
from backbone import RESNET_DEPTHS, ImageBackbone
from bev_encoder import BEVEncoder
from data import from_uv
from decoder import Queries, SparseExpertDecoder, Tracks, noisy_pose
from experts import JITTER_STD, RouterOutput
from lidar import ConvFuser, PillarBEV
from lwmd import FUSION_KINDS, align_bev, make_fusion, relative_pose
from seg_head import SegHead, TruthBEV
from slice_head import SliceHead

# --------------------------------------------------------------------------- configuration


@dataclass
class ModelConfig:
    """Every size and switch of the model (Table 5's ablations included; the balance loss
    weight lives in losses.LossConfig). Defaults: the paper-scale nuScenes setting (MapTracker's);
    the presets of every run, the toy one included, are config.PRESETS."""

    # geometry (docs/conventions.md "Coordinates", "BEV layout")
    roi: tuple[float, float] = (60.0, 30.0)          # (rx, ry) metres: x in [-rx/2, rx/2], y likewise
    bev_h: int = 50                                  # BEV rows, along y (MapTracker 60x30 m: 50)
    bev_w: int = 100                                 # BEV columns, along x (MapTracker: 100, 0.6 m cells)
    num_cams: int = 6                                # cameras per frame (nuScenes 6, AV2 7)
    image_size: tuple[int, int] = (480, 800)         # (H, W) input images (MapTracker), model_summary
    num_classes: int = 3                             # ped_crossing, divider, boundary
    num_points: int = 20                             # points per polyline
    seg_shape: tuple[int, int] = (100, 200)          # (Hs, Ws) of the seg head (MapTracker canvas 200x100)
    # backbone (ResNet + FPN, from scratch)
    backbone_depth: int = 50                         # ResNet depth: 10, 18, 34 (basic), 50, 101 (bottleneck)
    backbone_width: int = 64                         # channels of the stem / first stage (ResNet: 64)
    backbone_stages: int = 4                         # ResNet stages built (4: strides 4..32)
    fpn_levels: int = 3                              # last stages into the FPN (MapTracker: strides 8-32)
    modality: str = "camera"                         # F_t from: camera (the paper) | lidar | fusion (Table 7)
    bev_source: str = "cameras"                      # cameras | oracle: F_t from the ground-truth raster
                                                     # (a diagnostic: the decoder on perfect perception)
    # BEV encoder (BEVFormer); the FPN also has bev_dim channels
    bev_dim: int = 256                               # BEV / FPN channels C (MapTracker 256)
    encoder_layers: int = 2                          # BEVFormer layers (MapTracker 2, StreamMapNet 1)
    encoder_heads: int = 8                           # deformable attention heads (BEVFormer 8)
    pillar_z: tuple[float, float] = (-5.0, 3.0)      # pillar height range, metres (BEVFormer pc_range z)
    pillar_points: int = 4                           # D anchors per pillar (BEVFormer 4)
    points_per_anchor: int = 2                       # sampling points per anchor and level (BEVFormer 8 / 4)
    encoder_ffn_dim: int = 512                       # encoder FFN hidden width (BEVFormer 2C)
    # LiDAR branch (lidar.py; modality lidar or fusion)
    lidar_dim: int = 64                              # pillar feature channels (PointPillars 64)
    lidar_scale: int = 2                             # pillars per BEV cell along each axis (0.3 m at 0.6 m)
    lidar_z: tuple[float, float] = (-3.0, 5.0)       # metres, points kept (StreamMapNet's pc_range z)
    # temporal fusion (lwmd.py, Table 5 "+ LWMD")
    fusion: str = "lwmd"                             # none | stack (Eq. 1) | concat (MapTracker) | lwmd
    stack_frames: int = 5                            # S for stack / concat, current frame included
    # sparse expert tracking decoder
    dec_dim: int = 512                               # decoder width D (MapTracker 512)
    decoder_layers: int = 6                          # sparse expert transformer layers (paper 6)
    dec_heads: int = 8                               # self / cross attention heads
    dec_points: int = 1                              # sampling points per vertex and head (MapTracker 1)
    num_queries: int = 100                           # fresh queries TQ_init (MapTracker 100)
    max_tracks: int = 100                            # track-query slots TQ_element(t-1) (padded)
    track_score_thr: float = 0.4                     # propagate outputs with score >= this (MapTracker 0.4)
    track_noise_yaw: float = 0.08                    # training: std (rad) of the yaw noise on a track's
                                                     # pose (MapTracker's add_noise_to_pose)
    track_noise_xy: float = 0.25                     # training: std (m) of the x, y noise on it (MapTracker)
    use_experts: bool = True                         # sparse experts (True) or a dense SwiGLU FFN (Table 5)
    num_experts: int = 8                             # N experts per layer (paper 8)
    top_k: int = 2                                   # K experts per token (paper 2)
    expert_hidden: int = 704                         # SwiGLU hidden: 2/3 of MapTracker's 1024 FFN, to x64
    jitter_std: float = JITTER_STD                   # router input jitter (App. B, Table 8)
    # the levers: convergence aids of other papers (levers/), off in every preset, not the paper's model
    query_select: bool = False                       # fresh queries' references on the top seg-score cells
    dn_groups: int = 0                               # denoising groups, training only; 0 off
    dn_shift_noise: float = 2.0                      # metres, U(-a, a) shift of each noised GT element
    dn_point_noise: float = 0.5                      # metres, U(-b, b) jitter of each of its vertices
    dn_label_flip: float = 0.2                       # probability of a flipped label (DN-DETR 0.2)
    query_pos: str = "mlp"                           # positional query from the reference: mlp (raw) | sine
    mask_aux: bool = False                           # instance-mask auxiliary, training only
    pv_seg: bool = False                             # camera-view segmentation, training only
    # heads
    use_slice: bool = True                           # slice head branch (Table 5 "+ Slice Branch")
    seg_dim: int = 128                               # seg head hidden channels

    def __post_init__(self):
        for name in ("roi", "image_size", "seg_shape", "pillar_z", "lidar_z"):  # lists after JSON
            setattr(self, name, tuple(getattr(self, name)))
        check_config(self)                               # the checks, at the end of this file


BEV_SOURCES = ("cameras", "oracle")
MODALITIES = ("camera", "lidar", "fusion")


# --------------------------------------------------------------------------- outputs and state


@dataclass
class FrameOutput:
    """The model's prediction for one frame of B samples, Q = max_tracks + num_queries queries."""

    layers: list[dict]    # per decoder layer: "logits" (B, Q, 3) class logits (sigmoid, no background),
                          # "points" (B, Q, 20, 2) normalised (u, v) in [0, 1], "embed" (B, Q, D) features
    slice: dict | None    # the slice branch's prediction, same keys and shapes; None when off
    query_mask: Tensor    # (B, Q) bool, True for real queries (padding logits are PAD_LOGIT)
    prev_index: Tensor    # (B, Q) long: a track query's source index in the previous frame's output, else -1
    track_ids: Tensor     # (B, Q) long persistent ids: track queries keep theirs, fresh queries get one
                          # when promoted to a track at this frame, -1 otherwise
    seg: Tensor           # (B, 3, Hs, Ws) BEV segmentation logits (auxiliary loss)
    router: list[RouterOutput]   # one per decoder layer; empty when experts are off
    bev: Tensor           # (B, C, bev_h, bev_w) fused BEV
    levers: dict = field(default_factory=dict)   # what switched-on levers add in training (levers/:
                          # "dn", "masks", "pv_seg"); empty with every lever off

    def predictions(self, roi, b: int = 0) -> list[dict]:
        """Sample b as the evaluation reads it: prediction dicts by descending score (MapTracker's
        rule). The last decoder layer: each real query gives one prediction of its best class,
        score = that class's sigmoid, points (20, 2) in ego metres (data.from_uv), track_id
        (-1: none). Every real query is kept (no top-k cap: at most max_tracks + num_queries)."""
        last = self.layers[-1]
        score, cls = last["logits"][b].detach().float().sigmoid().max(-1)          # (Q,)
        xy = from_uv(last["points"][b].detach().double().cpu().numpy(), roi)      # (Q, 20, 2)
        score, cls = score.cpu().numpy(), cls.cpu().numpy()
        ids = self.track_ids[b].cpu().numpy()
        real = np.flatnonzero(self.query_mask[b].cpu().numpy())
        real = real[np.argsort(-score[real], kind="stable")]
        return [{"cls": int(cls[q]), "points": xy[q], "score": float(score[q]), "track_id": int(ids[q])}
                for q in real]


@dataclass
class State:
    """What the model carries from one frame to the next (opaque to callers)."""

    scenes: list[str]     # (B,) scene of each sample at the last frame
    ego2global: Tensor    # (B, 4, 4) float64 pose of the last frame
    bev: Tensor           # (B, C, bev_h, bev_w) last fused BEV, detached (BEV query initialisation)
    fusion: object        # the fusion module's memory (lwmd.py)
    tracks: Tracks | None  # confident outputs of the last frame, to become track queries (None: the
                           # frame ran without its vector path)
    next_id: Tensor       # (B,) long, the next unused track id of each sample (restarts per scene)


# --------------------------------------------------------------------------- the model


class MapExpert(nn.Module):
    """Backbone + FPN, BEV encoder, temporal fusion, sparse expert tracking decoder, heads."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.frozen: str | None = None            # the path freeze() holds frozen, if any
        # ImageNet statistics, the usual input normalisation of a ResNet
        self.register_buffer("pixel_mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), False)
        self.register_buffer("pixel_std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), False)
        if cfg.bev_source == "oracle":
            self.truth_bev = TruthBEV(cfg.num_classes, cfg.bev_dim, (cfg.bev_h, cfg.bev_w))
        if cfg.bev_source == "cameras" and cfg.modality != "lidar":
            self.backbone = ImageBackbone(cfg.backbone_depth, cfg.backbone_width, cfg.backbone_stages,
                                          cfg.fpn_levels, cfg.bev_dim)
            self.encoder = BEVEncoder(roi=cfg.roi, bev_h=cfg.bev_h, bev_w=cfg.bev_w, dim=cfg.bev_dim,
                                      layers=cfg.encoder_layers, heads=cfg.encoder_heads,
                                      levels=cfg.fpn_levels, num_cams=cfg.num_cams, pillar_z=cfg.pillar_z,
                                      num_z=cfg.pillar_points, points_per_z=cfg.points_per_anchor,
                                      ffn_dim=cfg.encoder_ffn_dim)
        if cfg.modality != "camera":
            self.lidar = PillarBEV(cfg.roi, (cfg.bev_h, cfg.bev_w), cfg.bev_dim, cfg.lidar_dim,
                                   cfg.lidar_scale, cfg.lidar_z)
        self.fuser = ConvFuser(cfg.bev_dim) if cfg.modality == "fusion" else None
        self.fusion = make_fusion(cfg.fusion, cfg.bev_dim, cfg.stack_frames, cfg.roi)
        self.decoder = SparseExpertDecoder(cfg, **levers.decoder_options(cfg))
        self.slice_head = (SliceHead(cfg.dec_dim, cfg.num_points, cfg.num_classes, (cfg.bev_h, cfg.bev_w))
                           if cfg.use_slice else None)
        self.seg_head = SegHead(cfg.bev_dim, cfg.seg_dim, cfg.num_classes, cfg.seg_shape)
        for name, module in levers.modules(cfg).items():    # the switched-on levers (levers/), built last,
            self.add_module(name, module)                  # so the rest initialises as without them

    def forward(self, images: Tensor, ego2img: Tensor, ego2global: Tensor, scenes: list[str],
                state: State | None = None, bev_truth: Tensor | None = None,
                lever_targets: levers.DNTargets | None = None, lidar: tuple[Tensor, Tensor] | None = None, *,
                vector: bool = True, backbone_grad: bool = True, tracks: bool = True
                ) -> tuple[FrameOutput, State]:
        """images (B, N, 3, H, W) in [0, 1]; ego2img (B, N, 4, 4); ego2global (B, 4, 4) float64;
        scenes: B scene names; state: the previous frame's State or None (first frame);
        bev_truth (B, 3, Hs, Ws): the ground-truth raster, only with bev_source="oracle";
        lever_targets: the frame's ground truth for the switched-on levers (levers.targets), or None;
        lidar: the sweeps, points (B, P, 4) x, y, z, intensity and mask (B, P) True for real
        points (data.stack_sweeps), only with modality lidar or fusion.
        The training stages (train.py) switch parts off: vector=False runs the BEV path alone (no
        queries, decoder or heads: FrameOutput.layers is empty); backbone_grad=False runs the
        image backbone without building its graph; tracks=False decodes from the fresh queries
        alone, ignoring the state's tracks."""
        self._check(images, ego2img, ego2global, scenes, state, bev_truth, lidar)
        B, N, _, H, W = images.shape
        dev = images.device
        ego2global = ego2global.double()
        same = [False] * B if state is None else [s == p for s, p in zip(scenes, state.scenes, strict=True)]
        keep = torch.tensor(same, dtype=torch.bool, device=dev)          # (B,) same scene as the state

        prev = prev_valid = prev2curr = track_in = memory = feats = None
        next_id = torch.zeros(B, dtype=torch.long, device=dev)
        if state is not None:
            prev2curr = relative_pose(state.ego2global, ego2global)       # (B, 4, 4)
            memory = self.fusion.reset(state.fusion, keep)
            next_id = state.next_id.masked_fill(~keep, 0)
            if tracks and state.tracks is not None:
                t = state.tracks
                track_in = Tracks(t.embed, t.points, t.ids.masked_fill(~keep[:, None], -1),
                                  t.src.masked_fill(~keep[:, None], -1))

        bev = self.truth_bev(bev_truth.to(images.dtype)) if bev_truth is not None else None  # the diagnostic
        if bev_truth is None and self.cfg.modality != "lidar":
            if state is not None:       # the encoder's BEV queries start from the aligned previous BEV
                prev, prev_valid = align_bev(state.bev, state.ego2global, ego2global, self.cfg.roi)
                prev_valid = prev_valid & keep.view(B, 1, 1, 1)
            with torch.set_grad_enabled(backbone_grad and torch.is_grad_enabled()):
                feats = self.backbone(((images.flatten(0, 1) - self.pixel_mean) / self.pixel_std))
            bev = self.encoder(feats, ego2img, (H, W), prev, prev_valid)    # F_t of the cameras
        if lidar is not None:           # Table 7: F_t of the LiDAR, or both fused (lidar.py)
            lidar_bev = self.lidar(lidar[0].to(images.dtype), lidar[1])
            bev = lidar_bev if self.fuser is None else self.fuser(bev, lidar_bev)
        bev, memory = self.fusion(bev, ego2global, memory)               # C_t
        seg = self.seg_head(bev)
        extra = levers.bev_outputs(self, feats, B)                      # of the BEV path's levers
        if not vector:                  # MapTracker's BEV pretraining: no vector path at all
            none = torch.zeros(B, 0, dtype=torch.long, device=dev)
            out = FrameOutput(layers=[], slice=None, query_mask=none.bool(), prev_index=none, track_ids=none,
                              seg=seg, router=[], bev=bev, levers=extra)
            return out, State(list(scenes), ego2global, bev.detach(), memory, None, next_id)
        if track_in is not None and self.training:     # MapTracker's training noise on the track pose
            prev2curr = noisy_pose(prev2curr, self.cfg.track_noise_yaw, self.cfg.track_noise_xy)
        # the vector path in float32 under mixed precision (train.amp): its polylines need float32's
        # resolution (bf16 resolves about 12 cm of a 60 m ROI), and it is a small share of the work
        with torch.autocast(dev.type, enabled=False):
            wide = self.decoder.input_proj.weight.dtype                  # float32, or float64 in tests
            bev32, seg32 = bev.to(wide), seg.to(wide)
            fresh_ref = levers.fresh_references(self, seg32, bev.shape[-2:])
            q = self.decoder.queries(B, track_in, prev2curr, fresh_ref)  # TQ(t)
            layers, routers, hidden, value = self.decoder(levers.queries(self, q, lever_targets), bev32)
            layers, routers, hidden, added = levers.decoded(self, q.mask.shape[1], layers, routers, hidden,
                                                            bev32)
            last = layers[-1]
            slice_out = (self.slice_head(hidden, last["points"].detach(), value, q.mask)
                         if self.slice_head is not None else None)

        track_out, track_ids, next_id = self._propagate(last, hidden, q, next_id)
        out = FrameOutput(layers=layers, slice=slice_out, query_mask=q.mask, prev_index=q.prev_index,
                          track_ids=track_ids, seg=seg, router=routers, bev=bev, levers=extra | added)
        return out, State(list(scenes), ego2global, bev.detach(), memory, track_out, next_id)

    def _propagate(self, last: dict, hidden: Tensor, q: Queries,
                   next_id: Tensor) -> tuple[Tracks, Tensor, Tensor]:
        """TQ_element for the next frame: the max_tracks best real queries with score >= threshold.

        last: the last layer's predictions; hidden (B, Q, D) its query features; q: TQ(t);
        next_id (B,). Returns the Tracks (detached), the frame's track ids (B, Q) and next_id.
        """
        T = self.cfg.max_tracks
        B, Q = q.mask.shape
        score = last["logits"].detach().sigmoid().amax(-1).masked_fill(~q.mask, -1.0)   # (B, Q)
        top, src = score.topk(T, dim=1)                                                  # (B, T)
        kept = top >= self.cfg.track_score_thr
        old = q.ids.gather(1, src)                                                       # -1: fresh query
        new = kept & (old < 0)
        ids = torch.where(kept, torch.where(new, next_id[:, None] + new.cumsum(1) - 1, old), -1)
        next_id = next_id + new.sum(1)
        # the frame's ids: the queries' own (track queries), then the promoted fresh queries'
        slot = torch.where(kept, src, Q)                                                 # Q = a dump column
        promoted = torch.full((B, Q + 1), -1, dtype=torch.long, device=src.device).scatter(1, slot, ids)
        track_ids = torch.where(promoted[:, :Q] >= 0, promoted[:, :Q], q.ids)
        pts = last["points"].detach()
        tracks = Tracks(embed=hidden.detach().gather(1, src[..., None].expand(B, T, hidden.shape[-1])),
                        points=pts.gather(1, src[..., None, None].expand(B, T, *pts.shape[2:])),
                        ids=ids, src=src.masked_fill(~kept, -1))
        return tracks, track_ids, next_id


    # ----------------------------------------------------------------------- the parts the stages train

    def paths(self) -> dict[str, list[nn.Module]]:
        """The model's two parts as MapTracker's training stages see them: "bev", what makes the
        fused BEV and its segmentation (backbone, encoder, LiDAR branch, fusion, seg head: MapTracker's
        `backbone` and `seg_decoder`), and "vector", what reads it (queries, decoder, heads)."""
        bev = [getattr(self, n) for n in ("truth_bev", "backbone", "encoder", "lidar", "fuser")
               if getattr(self, n, None) is not None]
        extra = levers.path_modules(self)
        return {"bev": [*bev, self.fusion, self.seg_head, *extra["bev"]],
                "vector": [m for m in (self.decoder, self.slice_head) if m is not None] + extra["vector"]}

    def freeze(self, path: str | None) -> None:
        """Freeze one path ("bev" or "vector"): its parameters get no gradient and its BatchNorm
        statistics stay as they are (its modules stay in eval mode, as MapTracker's `_freeze_bev`
        holds its BEV); None unfreezes everything."""
        self.frozen = path
        for name, modules in self.paths().items():
            for m in modules:
                m.requires_grad_(name != path)
        self.train(self.training)

    def train(self, mode: bool = True) -> MapExpert:
        super().train(mode)
        for m in self.paths().get(self.frozen, []):
            m.eval()
        return self

    def _check(self, images: Tensor, ego2img: Tensor, ego2global: Tensor, scenes: list[str],
               state: State | None, bev_truth: Tensor | None, lidar: tuple[Tensor, Tensor] | None) -> None:
        """forward's inputs: a ValueError that names the one that does not fit."""
        B, N, c = images.shape[0], self.cfg.num_cams, self.cfg

        def need(ok: bool, what: str) -> None:
            if not ok:
                raise ValueError(f"MapExpert: {what}")

        need((lidar is None) == (c.modality == "camera"), "lidar (points (B, P, 4), mask (B, P)) is given "
             f"exactly when ModelConfig.modality is 'lidar' or 'fusion' (it is {c.modality!r})")
        need(lidar is None or (lidar[0].dim() == 3 and lidar[0].shape[0] == B and lidar[0].shape[2] == 4
                               and lidar[1].shape == lidar[0].shape[:2]),
             f"lidar must be points ({B}, P, 4) and a mask ({B}, P), got "
             f"{[tuple(x.shape) for x in lidar or ()]}")
        need((bev_truth is None) != (c.bev_source == "oracle"), "bev_truth (B, 3, Hs, Ws), the ground-truth "
             "raster, is given exactly when ModelConfig.bev_source is 'oracle'")
        need(images.dim() == 5 and images.shape[1:3] == (N, 3),
             f"images must be (B, num_cams={N}, 3, H, W), got {tuple(images.shape)}")
        need(ego2img.shape == (B, N, 4, 4), f"ego2img must be {(B, N, 4, 4)}, got {tuple(ego2img.shape)}")
        need(ego2global.shape == (B, 4, 4), f"ego2global must be {(B, 4, 4)}, got {tuple(ego2global.shape)}")
        need(len(scenes) == B, f"scenes must have B={B} names, got {len(scenes)}")
        need(state is None or len(state.scenes) == B, f"state holds {len(state.scenes) if state else 0} "
             f"samples, the batch has {B} (pass state=None to start over)")


# --------------------------------------------------------------------------- configuration checks


def check_config(cfg: ModelConfig) -> None:
    """ModelConfig's checks (called by its __post_init__): a ValueError that names the field."""
    def need(ok: bool, what: str) -> None:
        if not ok:
            raise ValueError(f"ModelConfig.{what}")

    for name in ("bev_h", "bev_w", "num_cams", "num_classes", "backbone_width", "bev_dim", "encoder_heads",
                 "pillar_points", "points_per_anchor", "encoder_ffn_dim", "dec_dim", "decoder_layers",
                 "dec_heads", "dec_points", "num_queries", "num_experts", "top_k", "expert_hidden", "seg_dim",
                 "lidar_dim", "lidar_scale"):
        v = getattr(cfg, name)
        need(isinstance(v, int) and v >= 1, f"{name} must be an integer >= 1, got {v!r}")
    for name in ("encoder_layers", "max_tracks", "jitter_std", "track_noise_yaw", "track_noise_xy"):
        need(getattr(cfg, name) >= 0, f"{name} must be >= 0, got {getattr(cfg, name)}")
    need(cfg.num_points >= 2, f"num_points must be >= 2, got {cfg.num_points}")
    for name in ("roi", "image_size", "seg_shape", "pillar_z", "lidar_z"):
        need(len(getattr(cfg, name)) == 2, f"{name} must have 2 entries, got {getattr(cfg, name)!r}")
    need(min(cfg.roi) > 0 and min(cfg.image_size) >= 1 and min(cfg.seg_shape) >= 1,
         "roi, image_size and seg_shape must be positive")
    for name in ("pillar_z", "lidar_z"):
        low, high = getattr(cfg, name)
        need(low < high, f"{name} must be (low, high) with low < high, got {getattr(cfg, name)}")
    need(cfg.backbone_depth in RESNET_DEPTHS,
         f"backbone_depth must be one of {sorted(RESNET_DEPTHS)}, got {cfg.backbone_depth}")
    need(1 <= cfg.fpn_levels <= cfg.backbone_stages <= 4, "fpn_levels and backbone_stages need 1 <= "
         f"fpn_levels <= backbone_stages <= 4, got {cfg.fpn_levels} and {cfg.backbone_stages}")
    need(cfg.bev_source in BEV_SOURCES, f"bev_source must be one of {BEV_SOURCES}, got {cfg.bev_source!r}")
    need(cfg.modality in MODALITIES, f"modality must be one of {MODALITIES}, got {cfg.modality!r}")
    need(cfg.bev_source != "oracle" or cfg.modality == "camera",
         "bev_source='oracle' replaces the sensors; it needs modality='camera'")
    need(cfg.fusion in FUSION_KINDS, f"fusion must be one of {FUSION_KINDS}, got {cfg.fusion!r}")
    need(cfg.fusion not in ("stack", "concat") or cfg.stack_frames >= 2,
         f"stack_frames must be >= 2 for fusion={cfg.fusion!r}, got {cfg.stack_frames}")
    need(cfg.top_k <= cfg.num_experts, f"top_k ({cfg.top_k}) must be <= num_experts ({cfg.num_experts})")
    need(cfg.bev_dim % cfg.encoder_heads == 0 and cfg.dec_dim % cfg.dec_heads == 0,
         "bev_dim must be divisible by encoder_heads, dec_dim by dec_heads")
    need(0 <= cfg.track_score_thr <= 1, f"track_score_thr must be in [0, 1], got {cfg.track_score_thr}")
    levers.check(cfg, need)                              # the levers' settings
