"""OSKF-PT: one pose-refinement transformer stage (paper Sec. "OSKF Pose Transformer").

Order inside a stage, as in the paper:

1. self-attention over the K keypoint queries with q = k = Q + PosEmb(P_k), v = Q, where P_k are the
   keypoints projected with the current pose (normalised crop coords) and PosEmb the sinusoidal
   embedding; residual + LayerNorm -> Q_S.
2. multi-scale deformable attention from Q_S around P_k over the whole pyramid (samples outside the
   maps read zero, so keypoints outside the crop get zero features); residual + LayerNorm -> Z~.
   Z~ is also the query of the next stage (Q^t = Z~^{t-1}).
3. self-attention over Z~ (+ FFN), -> Q_P; global average pool; MLP -> [dR (6D), dgx, dgy, dgz].

Our choices where the paper is silent: residual + LayerNorm after each attention (DETR practice),
one FFN after the last self-attention, the last MLP layer initialised so that a stage starts near the
identity update (dR ~ I, dgamma ~ 0; tiny random weights, not zeros, so gradients reach every layer), a
LayerNorm (no affine) + GELU in that MLP, and dR applied to the **allocentric** rotation (the network sees
an object-centred crop, so its correction is allocentric too; converted back with the updated t).

Why the LayerNorm in the output MLP: while the sampled features say little yet about the pose error, the
cheapest way to lower the loss is to stop the head's output from varying, and the pooled input varies little
between crops, so a hidden unit is on for all crops or for none. With ReLU, AdamW drove every unit of every
refiner head off for good (no gradient reached the refiners at all); with a plain GELU, the heads of refiners
2 and 3 were all below zero again after 500 steps. Normalising the hidden vector per crop keeps about half
of the units on whatever the weights do. ``head_activation`` "relu" / "gelu" rebuild older checkpoints.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from crt6d.model.deform_attn import MSDeformAttn


def sine_embedding(points: torch.Tensor, dim: int, temperature: float = 10000.0) -> torch.Tensor:
    """points [B,K,2] in [0,1] -> [B,K,dim]: sin/cos of x then y at dim/4 geometric frequencies each."""
    n = dim // 4
    freqs = temperature ** (torch.arange(n, device=points.device, dtype=torch.float32) / n)
    ang = points.float()[..., None] * (2 * math.pi) / freqs  # [B,K,2,n]
    emb = torch.cat([ang.sin(), ang.cos()], dim=-1)  # [B,K,2,2n]
    return emb.flatten(-2).to(points.dtype)


def head_hidden(name: str, width: int) -> list[nn.Module]:
    """The output MLP's hidden nonlinearity by name: "relu", "gelu" or "layernorm_gelu" (a LayerNorm
    without affine parameters, then GELU: every crop's hidden vector has zero mean and unit variance over
    the units, so they cannot all be switched off together)."""
    if name == "relu":
        return [nn.ReLU()]
    if name == "gelu":
        return [nn.GELU()]
    if name == "layernorm_gelu":
        return [nn.LayerNorm(width, elementwise_affine=False), nn.GELU()]
    raise ValueError(f"unknown head activation {name!r}; choose relu, gelu or layernorm_gelu")


class OSKFPT(nn.Module):
    def __init__(self, d_model: int, ffn_dim: int, n_heads: int, n_levels: int, n_points: int, dropout: float = 0.0,
                 activation: str = "layernorm_gelu") -> None:
        super().__init__()
        self.d_model = d_model
        self.self_attn1 = nn.MultiheadAttention(d_model, n_heads, dropout=dropout, batch_first=True)
        self.norm1 = nn.LayerNorm(d_model)
        self.deform = MSDeformAttn(d_model, n_levels, n_heads, n_points)
        self.norm2 = nn.LayerNorm(d_model)
        self.self_attn2 = nn.MultiheadAttention(d_model, n_heads, dropout=dropout, batch_first=True)
        self.norm3 = nn.LayerNorm(d_model)
        self.ffn = nn.Sequential(nn.Linear(d_model, ffn_dim), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(ffn_dim, d_model))
        self.norm4 = nn.LayerNorm(d_model)
        self.drop = nn.Dropout(dropout)
        self.head = nn.Sequential(nn.Linear(d_model, d_model), *head_hidden(activation, d_model), nn.Linear(d_model, 9))
        with torch.no_grad():
            self.head[-1].weight.normal_(0.0, 1e-3)
            self.head[-1].bias.copy_(torch.tensor([1.0, 0, 0, 0, 1.0, 0, 0, 0, 0]))

    def forward(self, query: torch.Tensor, ref_points: torch.Tensor, features: list[torch.Tensor],
                return_pooled: bool = False):
        """query [B,K,d]; ref_points [B,K,2] normalised crop coords; features L x [B,d,H_l,W_l].

        Returns (delta [B,9] = dR rot6d (6) + dgamma (3), next_query Z~ [B,K,d],
        sampling locations [B,K,H,L,P,2], attention weights [B,K,H,L,P]); with ``return_pooled`` also the
        pooled feature [B,d] that the output MLP reads (what the verification head sees of this step).
        """
        pos = sine_embedding(ref_points, self.d_model).to(query.dtype)
        qk = query + pos
        q_s = self.norm1(query + self.drop(self.self_attn1(qk, qk, query, need_weights=False)[0]))
        z, loc, w = self.deform(q_s, ref_points, features)
        z = self.norm2(q_s + self.drop(z))
        q_p = self.norm3(z + self.drop(self.self_attn2(z, z, z, need_weights=False)[0]))
        q_p = self.norm4(q_p + self.drop(self.ffn(q_p)))
        pooled = q_p.mean(dim=1)
        delta = self.head(pooled)
        if return_pooled:
            return delta, z, loc, w, pooled
        return delta, z, loc, w
