"""Pure, batched pose geometry (torch). Units: mm; camera frame = OpenCV (x right, y down, z forward);
pixel centres at integer coordinates.

Conventions fixed here and used everywhere:

* 6D rotation (Zhou et al. 2019): ``x[..., :3] = a``, ``x[..., 3:] = b``; ``X = a/|a|``,
  ``Z = (X x b)/|X x b|``, ``Y = Z x X``; R has columns X, Y, Z. ``matrix_to_rot6d`` returns the first
  two columns, so ``rot6d_to_matrix(matrix_to_rot6d(R)) == R`` for any rotation. (The paper's
  "R2 = R3 x R2" is a typo for standard Gram-Schmidt.)
* Allocentric rotation: the object's rotation as seen by a camera that looks straight at it.
  ``R_ego = R_ray(t) @ R_allo`` where ``R_ray(t)`` is the minimal rotation taking the optical axis
  [0, 0, 1] onto the ray t/|t|. Always convert with the same t that is output.
* Square crop box ``box = (cx, cy, side)`` in full-image pixels. The crop covers the continuous span
  [cx - side/2, cx + side/2] and is resized to s x s, so crop pixel u' and image pixel u relate by
  ``u' = (u + 0.5 - (cx - side/2)) * s/side - 0.5``.
* SITE translation (GDR-Net / CRT-6D): with O = projection of the object origin,
  ``gamma_x = (O_x - cx)/side``, ``gamma_y = (O_y - cy)/side``,
  ``gamma_z = t_z / r / GAMMA_Z_UNIT_MM`` with r = s/side the resize ratio. The paper writes
  "r = s_bbox/s"; only the resize ratio makes gamma_z independent of distance (t_z ~ 1/side).
  Dividing by 1000 (our choice) brings gamma_z to O(1), like gamma_xy, so the paper's plain L1 on gamma
  weighs the three components comparably. gamma_z must stay positive.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

GAMMA_Z_UNIT_MM = 1000.0
_EPS = 1e-8


def rot6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """[..., 6] -> [..., 3, 3] rotation (columns X, Y, Z from Gram-Schmidt of a, b)."""
    a, b = x[..., 0:3], x[..., 3:6]
    X = F.normalize(a, dim=-1, eps=_EPS)
    Z = F.normalize(torch.linalg.cross(X, b, dim=-1), dim=-1, eps=_EPS)
    Y = torch.linalg.cross(Z, X, dim=-1)
    return torch.stack([X, Y, Z], dim=-1)


def axis_angle_to_matrix(w: torch.Tensor) -> torch.Tensor:
    """[..., 3] rotation vectors (radians) -> [..., 3, 3] (Rodrigues)."""
    theta = w.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    k = w / theta
    z = torch.zeros_like(k[..., 0])
    Kx = torch.stack([torch.stack([z, -k[..., 2], k[..., 1]], -1),
                      torch.stack([k[..., 2], z, -k[..., 0]], -1),
                      torch.stack([-k[..., 1], k[..., 0], z], -1)], -2)
    th = theta[..., None]
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(Kx.shape)
    return eye + torch.sin(th) * Kx + (1 - torch.cos(th)) * (Kx @ Kx)


def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] -> [..., 6]: the first two columns, concatenated."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def ray_rotation(t: torch.Tensor) -> torch.Tensor:
    """[..., 3] -> [..., 3, 3]: minimal rotation taking [0, 0, 1] onto t/|t| (t_z > 0 assumed).

    Rodrigues with v = z x u, c = u_z: R = I + [v]x + [v]x^2 / (1 + c). 1 + c is clamped at 1e-6,
    which only matters for rays behind the camera (never valid poses).
    """
    u = F.normalize(t, dim=-1, eps=_EPS)
    ux, uy, uz = u[..., 0], u[..., 1], u[..., 2]
    zero = torch.zeros_like(ux)
    # v = (-uy, ux, 0); skew matrix of v
    V = torch.stack([
        torch.stack([zero, zero, ux], -1),
        torch.stack([zero, zero, uy], -1),
        torch.stack([-ux, -uy, zero], -1),
    ], dim=-2)
    eye = torch.eye(3, dtype=t.dtype, device=t.device).expand(V.shape)
    k = 1.0 / (1.0 + uz).clamp_min(1e-6)
    return eye + V + (V @ V) * k[..., None, None]


def allo_to_ego(R_allo: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """R_allo [..., 3, 3], t [..., 3] mm -> R_ego [..., 3, 3]."""
    return ray_rotation(t) @ R_allo


def ego_to_allo(R_ego: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """R_ego [..., 3, 3], t [..., 3] mm -> R_allo [..., 3, 3]."""
    return ray_rotation(t).transpose(-1, -2) @ R_ego


def project_points(pts: torch.Tensor, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """pts [B,N,3] model mm, R [B,3,3], t [B,3] mm, K [B,3,3] -> uv [B,N,2] pixels.

    Depth is clamped at 1 mm so points behind the camera do not produce inf/NaN.
    """
    cam = pts @ R.transpose(-1, -2) + t[..., None, :]  # [B,N,3]
    z = cam[..., 2:3].clamp_min(1.0)
    uvw = (cam / z) @ K.transpose(-1, -2)  # [B,N,3]
    return uvw[..., :2]


def crop_intrinsics(K: torch.Tensor, box: torch.Tensor, s: int) -> torch.Tensor:
    """K [...,3,3] full image, box [...,3] (cx, cy, side) -> K of the s x s crop [...,3,3]."""
    a = s / box[..., 2]
    bx = (0.5 - box[..., 0] + box[..., 2] / 2) * a - 0.5
    by = (0.5 - box[..., 1] + box[..., 2] / 2) * a - 0.5
    zero, one = torch.zeros_like(a), torch.ones_like(a)
    A = torch.stack([
        torch.stack([a, zero, bx], -1),
        torch.stack([zero, a, by], -1),
        torch.stack([zero, zero, one], -1),
    ], dim=-2)
    return A @ K


def image_to_crop(uv: torch.Tensor, box: torch.Tensor, s: int) -> torch.Tensor:
    """uv [B,N,2] full-image px, box [B,3] -> [B,N,2] crop px."""
    a = (s / box[..., 2])[:, None, None]
    origin = (box[..., :2] - box[..., 2:3] / 2)[:, None, :]
    return (uv + 0.5 - origin) * a - 0.5


def t_to_gamma(t: torch.Tensor, box: torch.Tensor, K: torch.Tensor, s: int) -> torch.Tensor:
    """t [B,3] mm, box [B,3], K [B,3,3] full image -> gamma [B,3] (see module docstring)."""
    uvw = (K @ t[..., None])[..., 0]
    O = uvw[..., :2] / uvw[..., 2:3]
    side = box[..., 2]
    gxy = (O - box[..., :2]) / side[..., None]
    gz = t[..., 2] * side / (s * GAMMA_Z_UNIT_MM)
    return torch.cat([gxy, gz[..., None]], dim=-1)


def gamma_to_t(gamma: torch.Tensor, box: torch.Tensor, K: torch.Tensor, s: int) -> torch.Tensor:
    """gamma [B,3], box [B,3], K [B,3,3] full image -> t [B,3] mm (back-projection of O at depth t_z)."""
    side = box[..., 2]
    O = box[..., :2] + gamma[..., :2] * side[..., None]
    tz = gamma[..., 2] * s * GAMMA_Z_UNIT_MM / side
    homog = torch.cat([O, torch.ones_like(O[..., :1])], dim=-1)
    ray = (torch.linalg.inv(K) @ homog[..., None])[..., 0]  # z component == 1
    return ray / ray[..., 2:3] * tz[..., None]


def square_box(bbox_xywh: torch.Tensor, scale: float = 1.2) -> torch.Tensor:
    """[..., 4] (x, y, w, h) -> [..., 3] (cx, cy, side = scale * max(w, h))."""
    x, y, w, h = bbox_xywh.unbind(-1)
    return torch.stack([x + w / 2, y + h / 2, scale * torch.maximum(w, h)], dim=-1)


def rotation_angle_deg(R_a: torch.Tensor, R_b: torch.Tensor) -> torch.Tensor:
    """Angle of R_a^T R_b in degrees, [..., 3, 3] x2 -> [...]; acos argument clipped to [-1, 1]."""
    tr = (R_a.transpose(-1, -2) @ R_b).diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.rad2deg(torch.acos(((tr - 1) / 2).clamp(-1.0, 1.0)))
