"""The CRT-6D objective (paper Sec. "Objective Functions").

``L = lambda * L^0 + (1 - lambda) * sum_{i=1..N} L^i``, ``L^i = alpha * L_R^i + L_pos^i``, alpha = 3:

* ``L_R = mean_x || R x - R_gt x ||_1`` over the object's model points x, in **metres** (as GDR-Net;
  the paper gives no unit), min over the object's symmetry transforms S for symmetric objects
  (``R_gt (S_R x + S_t)``, NOCS-style), so a pose equivalent under a symmetry costs nothing;
* ``L_pos = || gamma - gamma_gt ||_1`` (invariant to symmetries); ``gamma_weights`` (``crt6d train
  --gamma-weights WX WY WZ``, default 1 1 1 = the paper's plain L1) weighs the three components, e.g.
  to give the depth term gamma_z more pull: per unit of gamma, an error in gamma_z moves the object
  ``1000 * s * f / (side**2 * t_z)`` times as many millimetres as one in gamma_x (s the crop size, f
  the focal length in px, side the crop box in px, t_z in mm; about 9 for the median real-dev crop at
  s = 128), so the plain L1 under-weighs depth against what ADD counts.

lambda schedule (``lambda_schedule``): ``"paper"`` (default) is the literal text: lambda = 0 for the
first 20% of iterations, then (N-1)/N. ``"coarse_first"`` reads the stated reason the other way round
(lambda = 1 for the first 20%: train the coarse head alone first), then (N-1)/N. ``"constant"``: always
(N-1)/N.

``trust`` (``crt6d train --cascade-trust TAU``, default 0 = off): refiners 2..N are trained only on the
crops whose *input* pose (the previous refiner's output) is already close in rotation, i.e. its
symmetric-aware mean point distance ``L_R`` is below ``TAU`` x the object's diameter; their loss is the
mean over those crops. Crops that one local correction cannot save (a flipped or 90-degree-off pose
after refiner 1) then no longer pull the later refiners towards doing nothing. The coarse head and
refiner 1 always see every crop.
"""

from __future__ import annotations

import torch

from crt6d.model.network import PoseOutput
from crt6d.model.objects import ObjectSet

PAPER_GAMMA_WEIGHTS = (1.0, 1.0, 1.0)  # plain L1 on gamma, the paper's position loss


def lambda_at(step: int, total: int, n_refiners: int, schedule: str = "paper", warm_frac: float = 0.2) -> float:
    late = (n_refiners - 1) / n_refiners if n_refiners > 0 else 1.0
    if n_refiners == 0:
        return 1.0
    if schedule == "constant":
        return late
    early = step < warm_frac * total
    if schedule == "paper":
        return 0.0 if early else late
    if schedule == "coarse_first":
        return 1.0 if early else late
    raise ValueError(f"unknown lambda schedule {schedule!r}")


class PoseLoss(torch.nn.Module):
    """Holds per-object model points (m) and padded symmetry transforms as buffers."""

    def __init__(self, objects: ObjectSet, alpha: float = 3.0, n_points: int = 500, trust: float = 0.0,
                 gamma_weights: tuple[float, float, float] = PAPER_GAMMA_WEIGHTS) -> None:
        super().__init__()
        if trust < 0:
            raise ValueError(f"trust must be >= 0 (0 = off), got {trust}")
        if len(gamma_weights) != 3 or min(gamma_weights) < 0:
            raise ValueError(f"gamma_weights must be three weights >= 0, got {gamma_weights}")
        self.register_buffer("gamma_weights", torch.tensor([float(w) for w in gamma_weights]))
        self.alpha = alpha
        self.trust = float(trust)
        pts = torch.from_numpy(objects.model_points[:, :n_points]).float() / 1000.0  # [N,M,3] m
        s_max = max(len(s) for s in objects.symmetries)
        sym = torch.eye(4).repeat(len(objects), s_max, 1, 1)
        for i, s in enumerate(objects.symmetries):
            sym[i, : len(s)] = torch.from_numpy(s)
            sym[i, len(s):] = torch.from_numpy(s[0])  # pad with identity (s[0] is identity)
        sym[..., :3, 3] /= 1000.0
        self.register_buffer("points", pts)
        self.register_buffer("sym", sym)
        self.register_buffer("diameters", torch.from_numpy(objects.diameters).float() / 1000.0)  # [N] m

    def rotation_loss(self, R: torch.Tensor, R_gt: torch.Tensor, obj_idx: torch.Tensor) -> torch.Tensor:
        """R [B,T,3,3], R_gt [B,3,3] -> [B,T] symmetric-aware mean L1 point distance (m)."""
        x = self.points[obj_idx]  # [B,M,3]
        S = self.sym[obj_idx]  # [B,S,4,4]
        xs = x[:, None] @ S[..., :3, :3].transpose(-1, -2) + S[:, :, None, :3, 3]  # [B,S,M,3]
        gt = xs @ R_gt[:, None].transpose(-1, -2)  # [B,S,M,3]
        est = x[:, None] @ R.transpose(-1, -2)  # [B,T,M,3]
        d = (est[:, :, None] - gt[:, None]).abs().sum(-1).mean(-1)  # [B,T,S]
        return d.min(-1).values

    def forward(self, out: PoseOutput, R_gt: torch.Tensor, gamma_gt: torch.Tensor, obj_idx: torch.Tensor,
                lam: float) -> tuple[torch.Tensor, dict]:
        """Total loss (scalar) and per-iteration parts {"L_R": [T], "L_pos": [T], "L": [T], "trusted": [T]}
        ("trusted": the fraction of crops each iteration's loss is averaged over; all 1 unless ``trust``)."""
        lr_b = self.rotation_loss(out.R.float(), R_gt.float(), obj_idx)  # [B,T]
        lp_b = ((out.gamma.float() - gamma_gt.float()[:, None]).abs() * self.gamma_weights).sum(-1)  # [B,T]
        weight = torch.ones_like(lr_b)
        if self.trust > 0 and lr_b.shape[1] > 2:  # refiner i >= 2 reads the pose of iteration i-1
            close = (lr_b[:, 1:-1].detach() < self.trust * self.diameters[obj_idx][:, None]).float()  # [B,T-2]
            weight = torch.cat([weight[:, :2], close], 1)
        n = weight.sum(0).clamp_min(1.0)  # [T]
        lr = (weight * lr_b).sum(0) / n  # [T]
        lp = (weight * lp_b).sum(0) / n  # [T]
        per = self.alpha * lr + lp
        if per.shape[0] == 1:
            total = per[0]
        else:
            total = lam * per[0] + (1 - lam) * per[1:].sum()
        return total, {"L_R": lr.detach(), "L_pos": lp.detach(), "L": per.detach(),
                       "trusted": weight.mean(0).detach()}
