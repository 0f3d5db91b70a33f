"""The verification head: a confidence for every pose of the cascade.

``confidence`` is the estimated probability that a pose is within 0.1 d ADD(-S) of the truth (d = the
object's diameter; ADD-S for symmetric objects). It is predicted per iteration (0 = the coarse or given
pose, 1..N = after each refinement step), so each trace step has its own, from what the network saw up to
that pose. The pose network is frozen: the head only reads its outputs, and a checkpoint without it serves
the same poses with no confidence (docs/architecture.md#confidence).

Inputs per pose ``t`` (:func:`features`; the groups are named in :data:`FEATURE_GROUPS`):

- ``box``: the agreement of the pose with the detection box the crop came from: the 2D box of the
  object's keypoints projected with pose t against the given box [x, y, w, h] (IoU, the four edge
  offsets and the log size ratios in units of the box, the share of keypoints inside it);
- ``update``: the size of the update that produced pose t and of the one before it (rotation in degrees,
  translation over the diameter, |log| depth ratio), and the drift from pose 0 (rotation, translation);
- ``scale``: the box size and the pose's depth (log);
- ``iteration`` and ``object``: one-hot;
- ``pooled``: the refiner's pooled feature at the step that produced pose t (the vector its output MLP
  reads; zeros for pose 0);
- ``edges``: image evidence in the crop for pose t's silhouette. The object's surface points
  (``n_edge_points`` of the checkpoint's model points) are projected into the crop; their outline is
  approximated by the farthest point in each of ``edge_bins`` angular sectors around their centroid
  (a star-shaped hull). Along that outline: the crop's Sobel gradient magnitude over its mean, the
  alignment of the gradient with the outline's normal, the gradient against rings at 0.8 and 1.2 x the
  radius, the colour contrast between those rings over the crop's colour spread, and the share of the
  outline inside the crop.

The head standardises the features (mean / std of its training set), runs an MLP (or a logistic
regression, ``hidden = 0``) to a logit, and calibrates it per iteration with Platt scaling
(``sigmoid(a_t * logit + b_t)``, fitted on a render set not used to fit the MLP). Training:
``crt6d train-verifier`` (:mod:`crt6d.model.train_verifier`).
"""

from __future__ import annotations

import json

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from crt6d.model import geometry as G

FEATURE_GROUPS = ("box", "update", "scale", "iteration", "object", "pooled", "edges")
#: what ``crt6d train-verifier`` fits by default: every group but ``pooled``, whose render-trained weights
#: did not carry over to real photos (docs/training.md, 2026-12-23)
DEFAULT_GROUPS = ("box", "update", "scale", "iteration", "object", "edges")
_GEOM = {"box": 8, "update": 8, "scale": 2, "edges": 5}
HIT_FACTOR = 0.1  # a pose is right when ADD(-S) < HIT_FACTOR x diameter


class VerifierConfig(BaseModel):
    """What the head reads and its size; stored as the checkpoint's ``verifier`` metadata."""

    model_config = ConfigDict(extra="forbid")

    n_iterations: int = Field(..., ge=0, description="refinement steps of the network (T = n_iterations + 1)")
    n_objects: int = Field(..., ge=1)
    d_model: int = Field(..., ge=1, description="width of the refiner's pooled feature")
    groups: list[str] = Field(default_factory=lambda: list(DEFAULT_GROUPS))
    hidden: int = Field(64, ge=0, description="MLP hidden width; 0 = logistic regression")
    hit_factor: float = HIT_FACTOR
    n_edge_points: int = Field(128, ge=8, description="edges: model points projected per pose")
    edge_bins: int = Field(32, ge=4, description="edges: angular sectors of the outline")

    def n_features(self) -> int:
        n = 0
        for g in self.groups:
            if g in _GEOM:
                n += _GEOM[g]
            elif g == "iteration":
                n += self.n_iterations + 1
            elif g == "object":
                n += self.n_objects
            elif g == "pooled":
                n += self.d_model
            else:
                raise ValueError(f"unknown feature group {g!r}; known: {FEATURE_GROUPS}")
        return n


def _box_features(kp2d: torch.Tensor, det: torch.Tensor) -> torch.Tensor:
    """kp2d [B,T,K,2] px, det [B,4] xywh -> [B,T,8]."""
    x1d, y1d = det[:, None, 0], det[:, None, 1]
    wd, hd = det[:, None, 2].clamp_min(1.0), det[:, None, 3].clamp_min(1.0)
    x2d, y2d = x1d + wd, y1d + hd
    S = torch.maximum(wd, hd)
    u, v = kp2d[..., 0], kp2d[..., 1]
    x1p, x2p = u.amin(-1), u.amax(-1)
    y1p, y2p = v.amin(-1), v.amax(-1)
    iw = (torch.minimum(x2p, x2d) - torch.maximum(x1p, x1d)).clamp_min(0)
    ih = (torch.minimum(y2p, y2d) - torch.maximum(y1p, y1d)).clamp_min(0)
    inter = iw * ih
    union = (x2p - x1p).clamp_min(0) * (y2p - y1p).clamp_min(0) + wd * hd - inter
    iou = inter / union.clamp_min(1e-6)
    inside = ((u >= x1d[..., None]) & (u <= x2d[..., None]) & (v >= y1d[..., None]) & (v <= y2d[..., None]))
    return torch.stack([
        iou, (x1p - x1d) / S, (y1p - y1d) / S, (x2p - x2d) / S, (y2p - y2d) / S,
        torch.log((x2p - x1p).clamp_min(1.0) / wd).clamp(-3, 3), torch.log((y2p - y1p).clamp_min(1.0) / hd).clamp(-3, 3),
        inside.float().mean(-1),
    ], -1).clamp(-10, 10)


def _update_features(R: torch.Tensor, t: torch.Tensor, diam: torch.Tensor) -> torch.Tensor:
    """R [B,T,3,3], t [B,T,3] mm, diam [B] mm -> [B,T,8]: update sizes of the step to t and of the one
    before (rotation deg / 10, |dt| / d, 10 |log depth ratio|), drift from pose 0 (deg / 90, |dt| / d)."""
    B, T = R.shape[:2]
    z = torch.zeros(B, 1, device=R.device)
    if T > 1:
        rot = G.rotation_angle_deg(R[:, :-1], R[:, 1:]) / 10.0
        mov = (t[:, 1:] - t[:, :-1]).norm(dim=-1) / diam[:, None]
        dep = 10.0 * torch.log(t[:, 1:, 2].clamp_min(1.0) / t[:, :-1, 2].clamp_min(1.0)).abs()
        step = torch.stack([torch.cat([z, rot], 1), torch.cat([z, mov], 1), torch.cat([z, dep], 1)], -1)  # [B,T,3]
    else:
        step = torch.zeros(B, T, 3, device=R.device)
    prev = torch.cat([torch.zeros(B, 1, 3, device=R.device), step[:, :-1]], 1)
    drift_r = G.rotation_angle_deg(R[:, :1].expand_as(R), R) / 90.0
    drift_t = (t - t[:, :1]).norm(dim=-1) / diam[:, None]
    return torch.cat([step, prev, drift_r[..., None], drift_t[..., None]], -1).clamp(-20, 20)


_SOBEL = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]) / 8.0


def _edge_features(images: torch.Tensor, uv: torch.Tensor, bins: int) -> torch.Tensor:
    """images [B,3,s,s] in [0, 1], uv [B,T,N,2] projected surface points in crop px -> [B,T,5]."""
    import math

    import torch.nn.functional as F

    B, T, N, _ = uv.shape
    s = images.shape[-1]
    img = images.float().contiguous()
    gray = img.mean(1, keepdim=True)
    kx = _SOBEL.to(img.device)[None, None]
    gx = F.conv2d(gray, kx, padding=1)
    gy = F.conv2d(gray, kx.transpose(-1, -2), padding=1)
    mag = (gx * gx + gy * gy + 1e-12).sqrt()
    c = uv.mean(2)  # [B,T,2]
    d = uv - c[:, :, None]
    r = d.norm(dim=-1)
    sector = ((torch.atan2(d[..., 1], d[..., 0]) + math.pi) * (bins / (2 * math.pi))).long().clamp(0, bins - 1)
    rmax = torch.zeros(B, T, bins, device=uv.device).scatter_reduce(2, sector, r, reduce="amax", include_self=True)
    th = (torch.arange(bins, device=uv.device) + 0.5) * (2 * math.pi / bins) - math.pi
    dirs = torch.stack([th.cos(), th.sin()], -1)  # [bins,2]

    def ring(f: float) -> torch.Tensor:
        return c[:, :, None] + f * rmax[..., None] * dirs

    def sample(maps: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:  # -> [B,C,T,bins]
        return F.grid_sample(maps, (pts + 0.5) / s * 2 - 1, mode="bilinear", padding_mode="zeros", align_corners=False)

    edge = ring(1.0)
    inside = ((edge >= 0) & (edge <= s - 1)).all(-1) & (rmax > 0.5)  # [B,T,bins]
    w = inside.float()
    n = w.sum(-1).clamp_min(1.0)
    g = sample(torch.cat([mag, gx, gy], 1), edge)
    m_b, gx_b, gy_b = g[:, 0], g[:, 1], g[:, 2]
    align = (gx_b * dirs[:, 0] + gy_b * dirs[:, 1]).abs() / (m_b + 1e-6)
    m_in, m_out = sample(mag, ring(0.8))[:, 0], sample(mag, ring(1.2))[:, 0]
    col = (sample(img, ring(0.8)) - sample(img, ring(1.2))).abs().mean(1)
    mean_mag = mag.mean((1, 2, 3))[:, None]
    spread = img.std(dim=(2, 3)).mean(1)[:, None].clamp_min(1e-3)
    e_mag = (m_b * w).sum(-1) / n
    return torch.stack([
        e_mag / mean_mag.clamp_min(1e-4),
        (m_b * align * w).sum(-1) / (m_b * w).sum(-1).clamp_min(1e-6),
        e_mag / (0.5 * ((m_in + m_out) * w).sum(-1) / n + 1e-4),
        (col * w).sum(-1) / n / spread,
        w.mean(-1),
    ], -1).clamp(0, 20)


def features(config: VerifierConfig, R: torch.Tensor, t: torch.Tensor, kp2d: torch.Tensor, obj_idx: torch.Tensor,
             det_box: torch.Tensor, diameters: torch.Tensor, pooled: torch.Tensor | None,
             images: torch.Tensor | None = None, box: torch.Tensor | None = None, K: torch.Tensor | None = None,
             points: torch.Tensor | None = None) -> torch.Tensor:
    """The head's input for every pose: R [B,T,3,3], t [B,T,3] mm, kp2d [B,T,K,2] full-image px, obj_idx [B],
    det_box [B,4] the detection box (x, y, w, h) px, diameters [B] mm, pooled [B,T,d] (needed with the
    ``pooled`` group); with the ``edges`` group also the crops ``images`` [B,3,s,s] in [0, 1], their crop
    boxes ``box`` [B,3] (cx, cy, side), ``K`` [B,3,3] and the objects' model points ``points`` [B,M,3] mm
    (the first ``n_edge_points`` are used) -> [B,T,F] float32 (F = ``config.n_features()``)."""
    R, t, kp2d, det_box = R.float(), t.float(), kp2d.float(), det_box.float()
    B, T = R.shape[:2]
    dev = R.device
    parts = []
    for g in config.groups:
        if g == "box":
            parts.append(_box_features(kp2d, det_box))
        elif g == "update":
            parts.append(_update_features(R, t, diameters.float()))
        elif g == "scale":
            S = torch.maximum(det_box[:, 2], det_box[:, 3]).clamp_min(1.0)
            parts.append(torch.stack([torch.log(S / 100.0)[:, None].expand(B, T),
                                      torch.log(t[..., 2].clamp_min(1.0) / 1000.0)], -1))
        elif g == "iteration":
            eye = torch.eye(config.n_iterations + 1, device=dev)[:T]
            parts.append(eye[None].expand(B, T, -1))
        elif g == "object":
            parts.append(torch.eye(config.n_objects, device=dev)[obj_idx.long()][:, None].expand(B, T, -1))
        elif g == "pooled":
            if pooled is None:
                raise ValueError("the pooled feature group needs the refiner's pooled features")
            parts.append(pooled.float())
        elif g == "edges":
            if images is None or box is None or K is None or points is None:
                raise ValueError("the edges feature group needs the crops, their boxes, K and the model points")
            pts = points[:, : config.n_edge_points].float()
            s = images.shape[-1]
            uv = G.project_points(pts[:, None].expand(B, T, *pts.shape[1:]).reshape(B * T, -1, 3),
                                  R.reshape(B * T, 3, 3), t.reshape(B * T, 3),
                                  K.float()[:, None].expand(B, T, 3, 3).reshape(B * T, 3, 3))
            uv = G.image_to_crop(uv, box.float()[:, None].expand(B, T, 3).reshape(B * T, 3), s)
            parts.append(_edge_features(images, uv.reshape(B, T, -1, 2), config.edge_bins))
    return torch.cat(parts, -1)


class VerifierHead(nn.Module):
    """features [B,T,F] -> calibrated confidence [B,T] in [0, 1] (see the module docstring)."""

    def __init__(self, config: VerifierConfig) -> None:
        super().__init__()
        self.config = config
        F, T = config.n_features(), config.n_iterations + 1
        self.register_buffer("mean", torch.zeros(F))
        self.register_buffer("std", torch.ones(F))
        if config.hidden > 0:
            self.mlp = nn.Sequential(nn.Linear(F, config.hidden), nn.ReLU(), nn.Linear(config.hidden, 1))
        else:
            self.mlp = nn.Sequential(nn.Linear(F, 1))
        self.register_buffer("calib_a", torch.ones(T))
        self.register_buffer("calib_b", torch.zeros(T))

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """Uncalibrated logits [B,T]."""
        return self.mlp((x.float() - self.mean) / self.std)[..., 0]

    def calibrate(self, z: torch.Tensor) -> torch.Tensor:
        """Logits [B,T] -> calibrated logits (Platt scaling per iteration)."""
        T = z.shape[1]
        return self.calib_a[:T] * z + self.calib_b[:T]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.calibrate(self.logits(x)))

    def to_json(self) -> str:
        return self.config.model_dump_json()

    @classmethod
    def from_state(cls, config_json: str, state: dict[str, torch.Tensor]) -> "VerifierHead":
        head = cls(VerifierConfig.model_validate(json.loads(config_json)))
        head.load_state_dict({k: v.float() for k, v in state.items()}, strict=True)
        return head.eval()
