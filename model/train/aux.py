"""Training-only dense auxiliary supervision of the backbone (our addition; not in the paper).

Why: trained from scratch (no ImageNet weights can be had here), the direct rotation regression of the
coarse head barely learns in a CPU budget: after 150k crops the training rotation error was still
~115 deg (README). Dense geometric targets, as in GDR-Net / CDPN, give the backbone a per-pixel signal
about the object's surface orientation instead of one 6D vector per crop.

:class:`AuxHead` reads the s/16 and s/8 pyramid levels (the coarse head reads s/16, the refiners all
levels), fuses them FPN-style and predicts at s/8: the visible-mask logit (1) and the model
coordinates / diameter of the visible surface (3). :class:`AuxLoss`: BCE on the visible fraction of
each cell + L1 on the coordinates where the cell is mostly visible and has depth, skipped for objects
with symmetries (their coordinates are ambiguous). The head is not part of the served checkpoint;
the model that serves is unchanged.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


STRIDE = 8  # the head predicts at s/8; the dataset's aux targets must use the same grid


class AuxHead(nn.Module):
    def __init__(self, d_model: int, hidden: int = 64) -> None:
        super().__init__()
        g = 8 if hidden % 8 == 0 else 1
        self.lateral = nn.Conv2d(d_model, hidden, 1)
        self.top = nn.Conv2d(d_model, hidden, 1)
        self.body = nn.Sequential(nn.Conv2d(hidden, hidden, 3, padding=1), nn.GroupNorm(g, hidden), nn.ReLU(inplace=True),
                                  nn.Conv2d(hidden, 4, 1))

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        """feats: the pyramid (finest first, at least s/8 and s/16) -> [B,4,s/8,s/8] (mask logit, xyz)."""
        f8, f16 = feats[-3], feats[-2]
        h = self.lateral(f8) + F.interpolate(self.top(f16), size=f8.shape[-2:], mode="nearest")
        return self.body(h)


class AuxLoss(nn.Module):
    def __init__(self, symmetric: list[bool]) -> None:
        super().__init__()
        self.register_buffer("symmetric", torch.tensor(symmetric, dtype=torch.bool))

    def forward(self, pred: torch.Tensor, aux_mask: torch.Tensor, xyz: torch.Tensor, xyz_weight: torch.Tensor,
                obj_idx: torch.Tensor, mask_weight: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
        """pred [B,4,g,g]; aux_mask [B,1,g,g] in [0,1]; xyz [B,3,g,g]; xyz_weight [B,1,g,g];
        mask_weight [B] (0 = this crop has no mask target; default all 1) -> (loss, parts)."""
        pred = pred.float()
        bce = F.binary_cross_entropy_with_logits(pred[:, :1], aux_mask.float(), reduction="none").flatten(1).mean(1)
        mw = torch.ones_like(bce) if mask_weight is None else mask_weight.float().reshape(-1)
        l_mask = (bce * mw).sum() / mw.sum().clamp_min(1.0)
        w = xyz_weight.float() * (~self.symmetric[obj_idx]).float()[:, None, None, None]
        l_xyz = ((pred[:, 1:] - xyz.float()).abs() * w).sum() / (3 * w.sum()).clamp_min(1.0)
        return l_mask + l_xyz, {"aux_mask": l_mask.detach(), "aux_xyz": l_xyz.detach()}


class TrainNet(nn.Module):
    """The model plus the auxiliary head, one forward for DDP: -> (PoseOutput, aux prediction)."""

    def __init__(self, model: nn.Module, aux: AuxHead) -> None:
        super().__init__()
        self.model, self.aux = model, aux

    def forward(self, images, obj_idx, box, K, restart=None):
        feats = self.model.encode(images)
        return self.model.decode(feats, obj_idx, box, K, restart=restart), self.aux(feats)
