"""Multi-scale deformable attention (Deformable-DETR, Zhu et al. 2021), pure PyTorch.

Shapes (B batch, Q queries, H heads, L levels, P points, C = d_model / H):

* ``query`` [B,Q,d_model]
* ``reference_points`` [B,Q,2] in [0,1] normalised crop coordinates (x, y); pixel u' of an s-pixel
  crop is (u' + 0.5)/s, which is exactly grid_sample's ``align_corners=False`` convention, so the same
  normalised point addresses the same image location at every level.
* ``values`` list of L maps [B,d_model,H_l,W_l]
* sampling offsets are predicted in **pixels of each level** and divided by (W_l, H_l); attention
  weights are a softmax over the L*P samples of each head jointly.
* samples outside a map read zeros (grid_sample ``padding_mode='zeros'``).

Returns the attended features [B,Q,d_model] and, for inspection, the sampling locations
[B,Q,H,L,P,2] (normalised) and attention weights [B,Q,H,L,P].
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def ms_deform_attn_core(values: list[torch.Tensor], locations: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """values: L x [B,H,C,H_l,W_l]; locations [B,Q,H,L,P,2] in [0,1]; weights [B,Q,H,L,P] -> [B,Q,H*C]."""
    B, Q, H, L, P, _ = locations.shape
    grids = 2 * locations - 1
    out = 0
    for lvl, v in enumerate(values):
        C = v.shape[2]
        v = v.flatten(0, 1)  # [B*H,C,H_l,W_l]
        g = grids[:, :, :, lvl].permute(0, 2, 1, 3, 4).flatten(0, 1)  # [B*H,Q,P,2]
        s = F.grid_sample(v, g.to(v.dtype), mode="bilinear", padding_mode="zeros", align_corners=False)  # [B*H,C,Q,P]
        w = weights[:, :, :, lvl].permute(0, 2, 1, 3).flatten(0, 1)  # [B*H,Q,P]
        out = out + (s * w[:, None].to(s.dtype)).sum(-1)  # [B*H,C,Q]
    out = out.view(B, H, -1, Q)
    return out.permute(0, 3, 1, 2).reshape(B, Q, -1)


class MSDeformAttn(nn.Module):
    def __init__(self, d_model: int = 256, n_levels: int = 4, n_heads: int = 8, n_points: int = 4) -> None:
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"d_model ({d_model}) must be divisible by n_heads ({n_heads})")
        self.d_model, self.n_levels, self.n_heads, self.n_points = d_model, n_levels, n_heads, n_points
        self.sampling_offsets = nn.Linear(d_model, n_heads * n_levels * n_points * 2)
        self.attention_weights = nn.Linear(d_model, n_heads * n_levels * n_points)
        self.value_proj = nn.Linear(d_model, d_model)
        self.output_proj = nn.Linear(d_model, d_model)
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        # Deformable-DETR init: offsets start on rays around the reference (one direction per head,
        # point j at distance j+1 pixels), attention uniform.
        nn.init.zeros_(self.sampling_offsets.weight)
        theta = torch.arange(self.n_heads, dtype=torch.float32) * (2.0 * math.pi / self.n_heads)
        grid = torch.stack([theta.cos(), theta.sin()], -1)
        grid = grid / grid.abs().max(-1, keepdim=True)[0]
        grid = grid.view(self.n_heads, 1, 1, 2).repeat(1, self.n_levels, self.n_points, 1)
        for j in range(self.n_points):
            grid[:, :, j, :] *= j + 1
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(grid.flatten())
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        nn.init.xavier_uniform_(self.value_proj.weight)
        nn.init.zeros_(self.value_proj.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def forward(self, query: torch.Tensor, reference_points: torch.Tensor, values: list[torch.Tensor]):
        """See module docstring. Returns (out [B,Q,d], locations [B,Q,H,L,P,2], weights [B,Q,H,L,P])."""
        B, Q, _ = query.shape
        H, L, P = self.n_heads, self.n_levels, self.n_points
        if len(values) != L:
            raise ValueError(f"expected {L} value levels, got {len(values)}")
        C = self.d_model // H
        vals = []
        sizes = []
        for v in values:
            Hl, Wl = v.shape[-2:]
            sizes.append((Wl, Hl))
            proj = self.value_proj(v.flatten(2).transpose(1, 2))  # [B,HW,d]
            vals.append(proj.transpose(1, 2).reshape(B, H, C, Hl, Wl))
        offsets = self.sampling_offsets(query).view(B, Q, H, L, P, 2)
        norm = torch.tensor(sizes, dtype=offsets.dtype, device=offsets.device)  # [L,2] (W,H)
        locations = reference_points[:, :, None, None, None, :].to(offsets.dtype) + offsets / norm[None, None, None, :, None, :]
        weights = self.attention_weights(query).view(B, Q, H, L * P).softmax(-1).view(B, Q, H, L, P)
        out = ms_deform_attn_core(vals, locations, weights)
        return self.output_proj(out), locations, weights
