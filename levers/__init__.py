"""The convergence levers: aids from other papers that make a DETR-style map decoder train faster,
each one off in every preset. None of them is part of MapExpert; they are here to be measured
against it (docs/experiments.md has what each did on the toy world).

| lever | file | from | switch |
|---|---|---|---|
| denoising queries | `denoising.py` | DN-DETR, DINO | `model.dn_groups=2` |
| query selection | `query_select.py` | Deformable DETR, DINO | `model.query_select=true` |
| sine positional queries | `sine_queries.py` | DAB-DETR, Conditional DETR, MapQR | `model.query_pos=sine` |
| instance masks | `mask_head.py` | Mask2Map, Mask2Former | `model.mask_aux=true` |
| perspective-view segmentation | `pv_seg.py` | MapTRv2 | `model.pv_seg=true` |
| sparse upcycling | `upcycling.py` | Sparse Upcycling | `train.upcycle_share=0.5` (dense first) |

This module is the one seam through which the paper's modules reach them. The model (mapexpert.py)
asks what a switched-on lever adds to it: its modules (`modules`, `path_modules`), the decoder's
options (`decoder_options`), the fresh queries' references (`fresh_references`), extra queries
(`queries`) and what leaves the decoder with them (`decoded`), outputs beside the BEV
(`bev_outputs`). The training step (train.py) asks what ground truth they read (`targets`), the
loss (losses.py) what they score (`prematched`, `loss_terms`), the loop (training/stages.py) for
the upcycling (`upcycle`). With every lever off each of these adds nothing. Their outputs travel
in FrameOutput.levers, a dict that is empty then.
"""
from __future__ import annotations

from torch import Tensor, nn

from data import from_uv
from levers.denoising import Denoising, DNTargets, split_denoising
from levers.mask_head import MaskHead, mask_loss
from levers.pv_seg import PVSegHead, pv_seg_loss
from levers.query_select import cell_scores, select_references
from levers.sine_queries import SinePositions
from levers.upcycling import ROUTER_STD, upcycle

__all__ = ["TERMS", "ROUTER_STD", "upcycle", "modules", "path_modules", "check", "decoder_options",
           "fresh_references", "queries", "decoded", "bev_outputs", "targets", "prematched", "loss_terms"]

TERMS = ("mask", "pv_seg")     # the loss terms the levers add beside Eq. 11's (zero when off)
PATHS = {"denoising": "vector", "mask_head": "vector", "pv_head": "bev"}   # the training path of each
QUERY_POS = ("mlp", "sine")    # phi of the decoder's positional query: raw coordinates | sine embedding


# --------------------------------------------------------------------------- the model's side


def modules(cfg) -> dict[str, nn.Module | None]:
    """The modules of the levers of a ModelConfig by the model attribute they go under, None where
    the lever is off."""
    return {"denoising": Denoising(cfg) if cfg.dn_groups else None,
            "mask_head": MaskHead(cfg.bev_dim, cfg.dec_dim) if cfg.mask_aux else None,
            "pv_head": PVSegHead(cfg.bev_dim, cfg.num_classes) if cfg.pv_seg else None}


def path_modules(model) -> dict[str, list[nn.Module]]:
    """The model's lever modules by the path they train with (MapExpert.paths)."""
    out = {"bev": [], "vector": []}
    for name, path in PATHS.items():
        if getattr(model, name) is not None:
            out[path].append(getattr(model, name))
    return out


def check(cfg, need) -> None:
    """The levers' settings of a ModelConfig (need(ok, message) raises naming the field)."""
    for name in ("dn_groups", "dn_shift_noise", "dn_point_noise"):
        need(getattr(cfg, name) >= 0, f"{name} must be >= 0, got {getattr(cfg, name)}")
    need(0 <= cfg.dn_label_flip <= 1, f"dn_label_flip must be in [0, 1], got {cfg.dn_label_flip}")
    need(cfg.query_pos in QUERY_POS, f"query_pos must be one of {QUERY_POS}, got {cfg.query_pos!r}")
    need(not cfg.pv_seg or (cfg.modality != "lidar" and cfg.bev_source == "cameras"),
         "pv_seg needs the camera images (modality camera or fusion)")


def decoder_options(cfg) -> dict:
    """SparseExpertDecoder's keyword options: the positional query's phi (sine queries) and whether
    the fresh queries learn their own references (not with query selection)."""
    phi = SinePositions(cfg.dec_dim, cfg.num_points) if cfg.query_pos == "sine" else None
    return {"phi": phi, "learned_refs": not cfg.query_select}


def fresh_references(model, seg: Tensor, bev_hw: tuple[int, int]) -> Tensor | None:
    """TQ_init's reference polylines (B, N, P, 2) from the segmentation logits (B, 3, Hs, Ws) with
    query selection; None otherwise (the decoder's learned ones)."""
    c = model.cfg
    if not c.query_select:
        return None
    return select_references(cell_scores(seg, bev_hw), c.num_queries, c.roi, c.num_points)


def queries(model, q, lever_targets: DNTargets | None):
    """TQ(t) with the denoising queries appended (training with dn_groups), else q itself."""
    if model.denoising is None or not model.training or lever_targets is None:
        return q
    return model.denoising(q, lever_targets)


def decoded(model, real: int, layers: list[dict], routers: list, hidden: Tensor, bev: Tensor
            ) -> tuple[list[dict], list, Tensor, dict]:
    """The decoder's outputs over TQ(t)'s `real` queries and any the levers appended -> (the real
    queries' layers, router outputs and hidden (B, real, D), what the levers add: "dn", the
    denoising queries' layers; "masks", each layer's instance masks on the BEV (B, Q, H, W) in
    training)."""
    extra = {}
    if layers and layers[0]["logits"].shape[1] > real:       # the denoising queries leave here: never
        layers, extra["dn"], routers, hidden = split_denoising(layers, routers, hidden, real)  # evaluated
    if model.training and model.mask_head is not None:
        extra["masks"] = model.mask_head([d["embed"] for d in layers], bev)
    return layers, routers, hidden, extra


def bev_outputs(model, feats: list[Tensor] | None, B: int) -> dict:
    """What the levers add beside the BEV in training: "pv_seg", the camera-view logits (B, N, 3, h,
    w) on the FPN's finest level (feats: the FPN's maps of the B * N images)."""
    if not model.training or model.pv_head is None:
        return {}
    return {"pv_seg": model.pv_head(feats[0], B)}


# --------------------------------------------------------------------------- the loss's side


def targets(tg, cfg) -> DNTargets | None:
    """The ground truth the model's levers read (losses.FrameTargets tg, ModelConfig cfg): the
    denoising queries' elements, ordering 0 of losses.permuted_targets being each element's own."""
    return DNTargets(tg.labels, tg.perms[:, :, 0], tg.mask) if cfg.dn_groups else None


def prematched(extra: dict, tg) -> list[tuple[dict, Tensor, tuple[Tensor, Tensor, Tensor], float]]:
    """Prediction sets whose matching is known, for the loss to score as it scores the matched
    queries (losses.pair_loss): per decoder layer the denoising queries, query g * E + e the noised
    copy of element e (levers/denoising.py), weighted 1 / G (an average over the groups). Each is
    (pred, query mask (B, G*E), (b, q, e), weight)."""
    if "dn" not in extra:
        return []
    E = tg.mask.shape[1]
    G = max(extra["dn"][0]["logits"].shape[1] // max(E, 1), 1)   # no element in the batch: no query
    mask = tg.mask.repeat(1, G)                                   # (B, G*E) real denoising queries
    b, k = mask.nonzero(as_tuple=True)
    return [(pred, mask, (b, k, k % E), 1.0 / G) for pred in extra["dn"]]


def loss_terms(extra: dict, pairs: list[tuple[Tensor, Tensor, Tensor]], tg, num_pos, cfg) -> list[Tensor]:
    """The levers' weighted loss terms, in TERMS order (LossConfig cfg; pairs: each decoder layer's
    matching (b, q, e); num_pos the cls / reg normaliser): the instance masks' BCE + dice, the camera
    view's BCE + dice; zero when off."""
    mask = pv = tg.seg.new_zeros(())
    xy = from_uv(tg.perms[:, :, 0], tg.roi) if "masks" in extra or "pv_seg" in extra else None
    if "masks" in extra:
        m_bce, m_dice = mask_loss(extra["masks"], pairs, xy, tg.closed, tg.labels, tg.mask, tg.roi, num_pos)
        mask = cfg.mask_weight * m_bce + cfg.mask_dice_weight * m_dice
    if "pv_seg" in extra:
        p_bce, p_dice = pv_seg_loss(extra["pv_seg"], xy, tg.labels, tg.mask, tg.ego2img, tg.image_hw)
        pv = cfg.pv_seg_weight * p_bce + cfg.pv_dice_weight * p_dice
    return [mask, pv]
