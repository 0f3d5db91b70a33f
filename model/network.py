"""CRT-6D: ResNet pyramid -> coarse pose from F3 -> cascade of OSKF-PT refiners.

How one model serves many objects (the paper leaves this open; our design):

* every object has its own K FPS surface keypoints (buffers ``keypoints`` [N,K,3] mm), which the
  refiners project with the current pose — the main object-specific signal;
* the initial query Q^0 = per-keypoint learned embedding + learned object embedding + a linear map of
  the keypoint's 3D position / object diameter, so queries know which object and which surface point
  they stand for;
* the coarse MLP adds a learned object embedding to its hidden layer (FiLM-like bias);
* all weights (backbone, heads, refiners) are shared by all objects; there are no per-class heads.

Pose bookkeeping inside the cascade: the state is (allocentric R, gamma); t comes from gamma by
back-projection with the full-image K, and R_ego = allo_to_ego(R_allo, t) with that same t. Geometry
runs in float32 even under autocast. With ``detach_pose`` the pose entering each refiner is detached
(the query still carries gradients), as in DeepIM/CosyPose-style iterative training.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from crt6d.model import geometry as G
from crt6d.model.backbone import build_backbone
from crt6d.model.config import ModelConfig
from crt6d.model.objects import ObjectSet
from crt6d.model.refiner import OSKFPT

_GZ_MIN = 1e-4

#: why a crop stopped refining (:class:`StopRule`), indexed by the codes in ``PoseOutput.stop_code``
STOP_REASONS = ("max_iterations", "converged", "deadline")
STOP_MAX_ITERATIONS, STOP_CONVERGED, STOP_DEADLINE = range(3)


@dataclasses.dataclass
class StopRule:
    """Anytime refinement (inference only): when each of the B crops of a batch stops refining.

    ``max_iter`` [B] long: the most steps per crop (default: every step asked for); ``min_deg`` /
    ``min_mm`` [B]: a crop has *converged* when its last update rotated it by less than ``min_deg`` degrees
    and moved it by less than ``min_mm`` mm (NaN: never); ``before_step(i, rows)``: called before step
    ``i`` (0-based) with the batch rows of the crops still refining, returns a bool per row (a tensor or
    array, or None) for the crops that must stop now (their deadline would pass during the step). A crop
    that stops leaves the batch: the later steps run on the others only (their features, queries and poses
    are index-selected), and its trajectory repeats its last pose up to T. ``on_stop(rows, out)``: called
    when crops stop while others go on, with their batch rows and a :class:`PoseOutput` of just them (the
    steps so far, ``n_run`` and ``stop_code`` set), so that their results can leave before the batch ends."""

    max_iter: torch.Tensor | None = None
    min_deg: torch.Tensor | None = None
    min_mm: torch.Tensor | None = None
    before_step: Callable[[int, torch.Tensor], object] | None = None
    on_stop: Callable[[torch.Tensor, "PoseOutput"], None] | None = None


@dataclasses.dataclass
class PoseOutput:
    """Per-iteration poses for B crops, T = n_iter + 1 (index 0 = coarse or the given initial pose).

    R [B,T,3,3] egocentric model->camera; t [B,T,3] mm; gamma [B,T,3] SITE (see geometry);
    kp2d [B,T,K,2] projected keypoints in full-image pixels; R_allo [B,T,3,3].
    sampling_locations / attention_weights (when requested): one entry per refiner,
    [B,K,H,L,P,2] in normalised crop coordinates and [B,K,H,L,P] (with a :class:`StopRule`, of the crops
    still refining at that step).
    pooled (with ``return_features``): [B,T,d] float32, at index i >= 1 the pooled feature that refinement
    step i read (zeros at index 0 and after a crop stopped); n_run / stop_code (with a :class:`StopRule`):
    [B] long, the steps each crop ran and why it stopped (:data:`STOP_REASONS`).
    """

    R: torch.Tensor
    t: torch.Tensor
    gamma: torch.Tensor
    kp2d: torch.Tensor
    R_allo: torch.Tensor
    sampling_locations: list[torch.Tensor] | None = None
    attention_weights: list[torch.Tensor] | None = None
    pooled: torch.Tensor | None = None
    n_run: torch.Tensor | None = None
    stop_code: torch.Tensor | None = None


class CoarseHead(nn.Module):
    """F3 [B,d,h,w] + object -> [B,9] = allocentric rot6d (6) + gamma (3, gamma_z raw)."""

    def __init__(self, d_model: int, channels: int, grid: int, hidden: int, n_objects: int) -> None:
        super().__init__()
        self.reduce = nn.Sequential(nn.Conv2d(d_model, channels, 1), nn.GroupNorm(8, channels), nn.ReLU(inplace=True))
        self.fc1 = nn.Linear(channels * grid * grid, hidden)
        self.obj = nn.Embedding(n_objects, hidden)
        self.fc2 = nn.Sequential(nn.ReLU(inplace=True), nn.Linear(hidden, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 9))
        with torch.no_grad():  # start near identity rotation, centred, gamma_z ~ softplus(0)
            self.fc2[-1].weight.mul_(0.01)
            self.fc2[-1].bias.copy_(torch.tensor([1.0, 0, 0, 0, 1.0, 0, 0, 0, 0]))

    def forward(self, f3: torch.Tensor, obj_idx: torch.Tensor) -> torch.Tensor:
        h = self.fc1(self.reduce(f3).flatten(1)) + self.obj(obj_idx)
        return self.fc2(h)


class CRT6D(nn.Module):
    def __init__(self, *, backbone: nn.Module, coarse: CoarseHead, refiners: list[OSKFPT], keypoints: torch.Tensor,
                 diameters: torch.Tensor, input_size: int, d_model: int, detach_pose: bool = True,
                 n_iterations: int | None = None, restart_query: bool = False) -> None:
        """``refiners``: one module per iteration, or a single one that every iteration reuses
        (``n_iterations`` > 1). ``restart_query``: each iteration starts from the initial queries."""
        super().__init__()
        self.backbone = backbone
        self.coarse = coarse
        self.refiners = nn.ModuleList(refiners)
        self.n_iterations = len(refiners) if n_iterations is None else int(n_iterations)
        if len(refiners) not in (self.n_iterations, 1) or (self.n_iterations > 0 and not refiners):
            raise ValueError(f"{len(refiners)} refiner modules for {self.n_iterations} iterations: "
                             "give one per iteration or a single shared one")
        self.restart_query = bool(restart_query)
        self.input_size = int(input_size)
        self.detach_pose = detach_pose
        n_obj, k, _ = keypoints.shape
        self.register_buffer("keypoints", keypoints.float())
        self.register_buffer("diameters", diameters.float())
        self.query_kp = nn.Embedding(k, d_model)
        self.query_obj = nn.Embedding(n_obj, d_model)
        self.query_xyz = nn.Linear(3, d_model)

    # -- stages ------------------------------------------------------------------------------------
    def encode(self, images: torch.Tensor) -> list[torch.Tensor]:
        """images [B,3,s,s] RGB in [0,1] -> pyramid, L maps [B,d,s/4..s/32]."""
        return self.backbone(images)

    def decode(self, feats: list[torch.Tensor], obj_idx: torch.Tensor, box: torch.Tensor, K: torch.Tensor,
               init_R: torch.Tensor | None = None, init_t: torch.Tensor | None = None,
               n_iter: int | None = None, return_attention: bool = False,
               restart: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
               stop: StopRule | None = None, return_features: bool = False) -> PoseOutput:
        """Coarse pose (or the given one) and ``n_iter`` refinements. See :meth:`forward`.

        ``restart = (R [B,3,3], t [B,3] mm, mask [B] bool)`` (training only): iteration 0 stays the
        coarse pose, but where ``mask`` is set the cascade starts from (R, t) instead of it.
        ``stop``: anytime refinement (:class:`StopRule`); without it every crop runs ``n_iter`` steps, as
        one batch. ``return_features``: also the pooled refiner features (``PoseOutput.pooled``)."""
        s = self.input_size
        n_iter = self.n_iterations if n_iter is None else int(n_iter)
        if not 0 <= n_iter <= self.n_iterations:
            raise ValueError(f"n_iter must be in [0, {self.n_iterations}], got {n_iter}")
        dev = feats[0].device
        box, K = box.to(dev, torch.float32), K.to(dev, torch.float32)
        kp3d = self.keypoints[obj_idx]  # [B,K,3]
        if (init_R is None) != (init_t is None):
            raise ValueError("init_R and init_t must be given together")
        if init_R is None:
            raw = self.coarse(feats[-2] if len(feats) >= 2 else feats[-1], obj_idx).float()
            R_allo = G.rot6d_to_matrix(raw[:, :6])
            gamma = torch.cat([raw[:, 6:8], F.softplus(raw[:, 8:9]) + _GZ_MIN], dim=1)
        else:
            init_R, init_t = init_R.to(dev, torch.float32), init_t.to(dev, torch.float32)
            with torch.autocast(dev.type, enabled=False):
                gamma = G.t_to_gamma(init_t, box, K, s)
                R_allo = G.ego_to_allo(init_R, init_t)
        Rs, ts, gs, kps, Ras = [], [], [], [], []
        pools: list[torch.Tensor] = []
        locs, weights = [], []
        B = int(obj_idx.shape[0])

        def pose(R_allo, gamma, box, K, kp3d):
            with torch.autocast(dev.type, enabled=False):
                t = G.gamma_to_t(gamma, box, K, s)
                R = G.allo_to_ego(R_allo, t)
                return R, t, G.project_points(kp3d, R, t, K)

        def record(R_allo, gamma, box, K, kp3d, rows=None):
            """Append this step's poses; ``rows``: the batch rows they belong to (None: all B crops), the
            other crops keep their last pose."""
            R, t, uv = pose(R_allo, gamma, box, K, kp3d)
            for lst, v in ((Rs, R), (ts, t), (gs, gamma), (kps, uv), (Ras, R_allo)):
                if rows is None:
                    lst.append(v)
                else:
                    full = lst[-1].clone()
                    full[rows] = v.to(full.dtype)
                    lst.append(full)
            return R, t, uv

        R_cur, t_cur, uv = record(R_allo, gamma, box, K, kp3d)
        if restart is not None:  # the cascade's start differs from the recorded iteration 0
            rR, rt, rmask = restart
            with torch.autocast(dev.type, enabled=False):
                rR, rt = rR.to(dev, torch.float32), rt.to(dev, torch.float32)
                m = rmask.to(dev)[:, None]
                gamma = torch.where(m, G.t_to_gamma(rt, box, K, s), gamma)
                R_allo = torch.where(m[..., None], G.ego_to_allo(rR, rt), R_allo)
            R_cur, t_cur, uv = pose(R_allo, gamma, box, K, kp3d)
        query0 = (self.query_kp.weight[None] + self.query_obj(obj_idx)[:, None]
                  + self.query_xyz(kp3d / self.diameters[obj_idx][:, None, None])).to(feats[0].dtype)
        query = query0
        if return_features:
            pools.append(torch.zeros(B, self.query_kp.weight.shape[1], device=dev))
        rows = None  # batch rows of the crops still refining (None: all B, the batch is not cut)
        n_run = torch.zeros(B, dtype=torch.long, device=dev) if stop is not None else None
        codes = torch.zeros(B, dtype=torch.long, device=dev) if stop is not None else None
        converged = None
        for i in range(n_iter):
            if stop is not None:  # which crops stop before this step, and why; they leave the batch
                cur = torch.arange(B, device=dev) if rows is None else rows
                halt = torch.zeros(cur.shape[0], dtype=torch.bool, device=dev)
                code = torch.full_like(cur, STOP_MAX_ITERATIONS)
                if stop.max_iter is not None:
                    halt |= stop.max_iter.to(dev)[cur] <= i
                if converged is not None:
                    c = converged & ~halt
                    code[c] = STOP_CONVERGED
                    halt |= c
                if stop.before_step is not None and not bool(halt.all()):
                    d = stop.before_step(i, cur)
                    if d is not None:
                        d = torch.as_tensor(d, dtype=torch.bool).to(dev) & ~halt
                        code[d] = STOP_DEADLINE
                        halt |= d
                if bool(halt.any()):
                    codes[cur[halt]] = code[halt]
                    keep = (~halt).nonzero()[:, 0]
                    if keep.numel() == 0:
                        rows = cur[:0]
                        break
                    if stop.on_stop is not None:  # they are done: hand them over before the others go on
                        gone = cur[halt]
                        pick = lambda lst: torch.stack(lst, 1).index_select(0, gone)  # noqa: E731
                        stop.on_stop(gone, PoseOutput(
                            R=pick(Rs), t=pick(ts), gamma=pick(gs), kp2d=pick(kps), R_allo=pick(Ras),
                            pooled=pick(pools) if return_features else None,
                            n_run=n_run.index_select(0, gone), stop_code=codes.index_select(0, gone)))
                    rows = cur[keep]
                    feats = [f.index_select(0, keep) for f in feats]
                    query0, query, kp3d = query0.index_select(0, keep), query.index_select(0, keep), kp3d.index_select(0, keep)
                    box, K = box.index_select(0, keep), K.index_select(0, keep)
                    R_allo, gamma, uv = R_allo.index_select(0, keep), gamma.index_select(0, keep), uv.index_select(0, keep)
                    R_cur, t_cur = R_cur.index_select(0, keep), t_cur.index_select(0, keep)
            if self.detach_pose:
                R_allo, gamma, uv = R_allo.detach(), gamma.detach(), uv.detach()
            ref = ((G.image_to_crop(uv, box, s) + 0.5) / s).clamp(-1.0, 2.0)
            refiner = self.refiners[i if len(self.refiners) > 1 else 0]
            out = refiner(query0 if self.restart_query else query, ref, feats, return_pooled=return_features)
            delta, query, loc, w = out[:4]
            delta = delta.float()
            with torch.autocast(dev.type, enabled=False):
                R_allo = G.rot6d_to_matrix(delta[:, :6]) @ R_allo
                gamma = torch.cat([gamma[:, :2] + delta[:, 6:8],
                                   (gamma[:, 2:3] * (1 + torch.tanh(delta[:, 8:9]))).clamp_min(_GZ_MIN)], dim=1)
            R_new, t_new, uv = record(R_allo, gamma, box, K, kp3d, rows)
            if return_features:
                if rows is None:
                    pools.append(out[4].float())
                else:
                    full = torch.zeros_like(pools[0])
                    full[rows] = out[4].float()
                    pools.append(full)
            if stop is not None:
                n_run[slice(None) if rows is None else rows] += 1
                if stop.min_deg is not None and stop.min_mm is not None:
                    cur = torch.arange(B, device=dev) if rows is None else rows
                    with torch.autocast(dev.type, enabled=False):
                        moved_deg = G.rotation_angle_deg(R_cur, R_new)
                        moved_mm = (t_new - t_cur).norm(dim=-1)
                    converged = (moved_deg < stop.min_deg.to(dev)[cur]) & (moved_mm < stop.min_mm.to(dev)[cur])
            R_cur, t_cur = R_new, t_new
            if return_attention:
                locs.append(loc.float()); weights.append(w.float())
        for lst in (Rs, ts, gs, kps, Ras) + ((pools,) if return_features else ()):
            while len(lst) < n_iter + 1:  # every crop stopped early: repeat the last poses up to T
                lst.append(lst[-1] if lst is not pools else torch.zeros_like(pools[0]))
        return PoseOutput(
            R=torch.stack(Rs, 1), t=torch.stack(ts, 1), gamma=torch.stack(gs, 1), kp2d=torch.stack(kps, 1),
            R_allo=torch.stack(Ras, 1),
            sampling_locations=locs if return_attention else None,
            attention_weights=weights if return_attention else None,
            pooled=torch.stack(pools, 1) if return_features else None,
            n_run=n_run, stop_code=codes,
        )

    def forward(self, images: torch.Tensor, obj_idx: torch.Tensor, box: torch.Tensor, K: torch.Tensor,
                init_R: torch.Tensor | None = None, init_t: torch.Tensor | None = None,
                n_iter: int | None = None, return_attention: bool = False,
                restart: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None) -> PoseOutput:
        """Estimate and refine the pose of B crops.

        images [B,3,s,s] RGB in [0,1]; obj_idx [B] long (index into the object set, not the BOP id);
        box [B,3] square crop (cx, cy, side) in full-image px; K [B,3,3] full-image intrinsics;
        init_R [B,3,3], init_t [B,3] mm: optional initial poses (refine-only, iteration 0 = them);
        n_iter: refinement steps (default: all refiners); restart: see :meth:`decode` (training only).
        Returns :class:`PoseOutput` with T = n_iter+1.
        """
        return self.decode(self.encode(images), obj_idx, box, K, init_R, init_t, n_iter, return_attention, restart)


def build_model(config: ModelConfig, objects: ObjectSet) -> CRT6D:
    """The only place that reads a ModelConfig to build the network."""
    if objects.keypoints.shape[1] != config.n_keypoints:
        raise ValueError(f"object set has {objects.keypoints.shape[1]} keypoints per object, "
                         f"config wants {config.n_keypoints}")
    s = config.input_size
    backbone = build_backbone(config.backbone, config.d_model, config.n_levels, config.pretrained_backbone)
    grid = s // 16 if config.n_levels >= 2 else s // 32
    coarse = CoarseHead(config.d_model, config.coarse_channels, grid, config.coarse_hidden, len(objects))
    refiners = [OSKFPT(config.d_model, config.ffn_dim, config.n_heads, config.n_levels, config.n_points, config.dropout,
                       config.head_activation)
                for _ in range(min(config.n_refiners, 1) if config.share_refiners else config.n_refiners)]
    return CRT6D(backbone=backbone, coarse=coarse, refiners=refiners,
                 keypoints=torch.from_numpy(objects.keypoints), diameters=torch.from_numpy(objects.diameters),
                 input_size=s, d_model=config.d_model, detach_pose=config.detach_pose,
                 n_iterations=config.n_refiners, restart_query=config.restart_query)
