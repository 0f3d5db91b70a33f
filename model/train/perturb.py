"""Random pose perturbations around the ground truth (training-only refiner starts; noisy-GT eval).

``perturb_poses`` composes a random rotation exp([w]x) with w ~ N(0, sigma_rot^2 I) (radians per axis)
onto the allocentric rotation, and perturbs the SITE translation: gamma_xy += N(0, sigma_xy^2) (crop
sides), gamma_z *= exp(N(0, sigma_z^2)). So the noise is defined in the frame the network sees (the
crop), like DeepIM / CosyPose's refiner training, and t stays in front of the camera.
"""

from __future__ import annotations

import math

import torch

from crt6d.model import geometry as G


DEFAULT_NOISE = (15.0, 0.05, 0.1)  # rotation sigma per axis (deg), crop-centre shift (crop sides), log-depth


def perturb_poses(R: torch.Tensor, t: torch.Tensor, box: torch.Tensor, K: torch.Tensor, s: int,
                  generator: torch.Generator, rot_deg: float = DEFAULT_NOISE[0], xy: float = DEFAULT_NOISE[1],
                  z: float = DEFAULT_NOISE[2], min_scale: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """R [B,3,3], t [B,3] mm, box [B,3], K [B,3,3] -> perturbed (R [B,3,3], t [B,3]).

    ``min_scale`` < 1: each crop's three sigmas are multiplied by one factor drawn log-uniformly from
    [min_scale, 1], so the perturbations cover small errors as well as large ones."""
    B = R.shape[0]
    dt = R.dtype
    if not 0.0 < min_scale <= 1.0:
        raise ValueError(f"min_scale must be in (0, 1], got {min_scale}")
    # [B,1]; no draw at min_scale 1, so fixed-sigma runs keep their random stream
    scale = torch.exp(math.log(min_scale) * torch.rand(B, 1, generator=generator, dtype=torch.float64)) if min_scale < 1.0 else 1.0

    def randn(*shape):
        return (torch.randn(*shape, generator=generator, dtype=torch.float64) * scale).to(device=R.device, dtype=dt)

    w = randn(B, 3) * math.radians(rot_deg)
    gamma = G.t_to_gamma(t, box, K, s)
    gamma = torch.cat([gamma[:, :2] + randn(B, 2) * xy, gamma[:, 2:3] * torch.exp(randn(B, 1) * z)], dim=1)
    t_new = G.gamma_to_t(gamma, box, K, s)
    R_allo = G.axis_angle_to_matrix(w) @ G.ego_to_allo(R, t)
    return G.allo_to_ego(R_allo, t_new), t_new
