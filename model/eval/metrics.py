"""Pose error functions (pure numpy), in the style of the BOP toolkit's ``pose_error.py``.

Every function takes an estimated pose ``(R_est [3,3], t_est [3])`` and a ground-truth pose
``(R_gt, t_gt)`` in the project convention (row-major R model->camera, t in mm, OpenCV camera) plus
what the definition needs (model points in mm, intrinsics K, symmetry transforms). Side effects such as
rendering are injected as arguments (see :func:`vsd`). Each docstring cites the definition it follows.

References
    [Hinterstoisser12] Hinterstoisser et al., "Model based training, detection and pose estimation of
        texture-less 3D objects in heavily cluttered scenes", ACCV 2012 (ADD, ADI/ADD-S).
    [Xiang18] Xiang et al., "PoseCNN", RSS 2018 (ADD(-S) AUC up to 10 cm on YCB-Video).
    [Shotton13] Shotton et al., "Scene coordinate regression forests", CVPR 2013 (n deg, n cm).
    [Hodan18] Hodan et al., "BOP: Benchmark for 6D object pose estimation", ECCV 2018 (VSD).
    [Hodan20] Hodan et al., "BOP Challenge 2020 on 6D object localization", ECCVW 2020 (MSSD, MSPD,
        VSD with visibility 'bop19', symmetry discretisation).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np

from crt6d.model.symmetry import axis_angle_matrix, symmetry_transforms  # noqa: F401  (used by callers)

try:  # scipy is a soft dependency: the nearest-neighbour search falls back to chunked numpy.
    from scipy.spatial import cKDTree as _KDTree
except ImportError:  # pragma: no cover - exercised only without scipy
    _KDTree = None

__all__ = [
    "transform_points",
    "project_points",
    "add",
    "adi",
    "add_s_auto",
    "re",
    "te",
    "n_deg_n_cm",
    "mssd",
    "mspd",
    "vsd",
    "depth_to_distance",
    "visibility_mask",
    "auc_posecnn",
    "as_symmetry_array",
]


def _pose(R, t) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    return R, t


def transform_points(pts: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``R p + t`` for every row of ``pts`` [N,3] -> [N,3] (float64, mm)."""
    R, t = _pose(R, t)
    return np.asarray(pts, dtype=np.float64) @ R.T + t


def project_points(pts: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Pinhole projection of model points [N,3] with pose (R, t) and intrinsics K -> [N,2] pixels.

    OpenCV convention: x right, y down, z forward, pixel centres at integer coordinates.
    """
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    pc = transform_points(pts, R, t)  # [N,3]
    uvw = pc @ K.T
    return uvw[:, :2] / uvw[:, 2:3]


def add(R_est, t_est, R_gt, t_gt, pts: np.ndarray) -> float:
    """ADD, average distance of model points [Hinterstoisser12]:
    ``e = mean_x || (R_gt x + t_gt) - (R_est x + t_est) ||`` (mm).
    """
    d = transform_points(pts, R_gt, t_gt) - transform_points(pts, R_est, t_est)
    return float(np.linalg.norm(d, axis=1).mean())


def _nn_dist(query: np.ndarray, ref: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """Distance from every query point [N,3] to its nearest point of ``ref`` [M,3]."""
    if _KDTree is not None:
        return _KDTree(ref).query(query, k=1)[0]
    out = np.empty(len(query))
    ref_sq = (ref**2).sum(1)
    for i in range(0, len(query), chunk):  # pragma: no cover - scipy is installed here
        q = query[i : i + chunk]
        d2 = (q**2).sum(1)[:, None] - 2.0 * q @ ref.T + ref_sq[None, :]
        out[i : i + chunk] = np.sqrt(np.maximum(d2.min(1), 0.0))
    return out


def adi(R_est, t_est, R_gt, t_gt, pts: np.ndarray) -> float:
    """ADI / ADD-S, average distance to the closest model point [Hinterstoisser12]:
    ``e = mean_{x1} min_{x2} || (R_gt x1 + t_gt) - (R_est x2 + t_est) ||`` (mm),
    i.e. for every GT-posed point the nearest estimated point (nearest neighbour by a KD-tree).
    """
    return float(_nn_dist(transform_points(pts, R_gt, t_gt), transform_points(pts, R_est, t_est)).mean())


def add_s_auto(R_est, t_est, R_gt, t_gt, pts: np.ndarray, symmetric: bool) -> float:
    """ADD(-S): :func:`adi` for symmetric objects, :func:`add` otherwise ([Xiang18], BOP 'ad')."""
    return adi(R_est, t_est, R_gt, t_gt, pts) if symmetric else add(R_est, t_est, R_gt, t_gt, pts)


def re(R_est, R_gt) -> float:
    """Rotation error in degrees: ``arccos((tr(R_est^T R_gt) - 1) / 2)`` with the cosine clipped to
    [-1, 1] (rounding can push it slightly outside) [Shotton13; BOP pose_error.re]."""
    R_est = np.asarray(R_est, dtype=np.float64).reshape(3, 3)
    R_gt = np.asarray(R_gt, dtype=np.float64).reshape(3, 3)
    cos = 0.5 * (np.trace(R_est.T @ R_gt) - 1.0)
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def te(t_est, t_gt) -> float:
    """Translation error ``|| t_gt - t_est ||_2`` in the unit of t (mm) [Shotton13; BOP pose_error.te]."""
    return float(np.linalg.norm(np.asarray(t_gt, np.float64).reshape(3) - np.asarray(t_est, np.float64).reshape(3)))


def n_deg_n_cm(R_est, t_est, R_gt, t_gt, n_deg: float, n_cm: float) -> bool:
    """n deg, n cm correctness [Shotton13]: ``re < n_deg`` and ``te < 10 * n_cm`` (t in mm), strict."""
    return re(R_est, R_gt) < n_deg and te(t_est, t_gt) < 10.0 * n_cm


# ----------------------------------------------------------------------------------------- symmetries


def as_symmetry_array(syms) -> np.ndarray:
    """Normalise a symmetry set to float64 [S,4,4]. Accepts [S,4,4] / [4,4] arrays, or a sequence of
    ``{"R": [3,3], "t": [3] or [3,1]}`` dicts (BOP toolkit style). ``None`` -> identity only."""
    if syms is None or len(syms) == 0:
        return np.eye(4)[None]
    if isinstance(syms, np.ndarray) or (len(syms) and not isinstance(syms[0], Mapping)):
        arr = np.asarray(syms, dtype=np.float64)
        return arr.reshape(-1, 4, 4)
    out = np.tile(np.eye(4), (len(syms), 1, 1))
    for i, s in enumerate(syms):
        out[i, :3, :3] = np.asarray(s["R"], np.float64).reshape(3, 3)
        out[i, :3, 3] = np.asarray(s["t"], np.float64).reshape(3)
    return out


def _sym_gt_points(pts: np.ndarray, R_gt, t_gt, syms: np.ndarray) -> np.ndarray:
    """GT-posed points under every symmetry: ``R_gt (S_R x + S_t) + t_gt`` -> [S,N,3]."""
    R_gt, t_gt = _pose(R_gt, t_gt)
    Rs = np.einsum("ij,sjk->sik", R_gt, syms[:, :3, :3])  # [S,3,3]
    ts = syms[:, :3, 3] @ R_gt.T + t_gt  # [S,3]
    return np.einsum("nk,sik->sni", np.asarray(pts, np.float64), Rs) + ts[:, None, :]


def mssd(R_est, t_est, R_gt, t_gt, pts: np.ndarray, syms, chunk: int = 64) -> float:
    """Maximum Symmetry-aware Surface Distance [Hodan20]:
    ``e = min_{S in S_M} max_{x in V_M} || (R_est x + t_est) - (R_gt (S x) + t_gt) ||`` (mm),
    with S_M the (discretised) symmetry transforms of the model, identity included.
    """
    syms = as_symmetry_array(syms)
    pe = transform_points(pts, R_est, t_est)  # [N,3]
    best = np.inf
    for i in range(0, len(syms), chunk):
        pg = _sym_gt_points(pts, R_gt, t_gt, syms[i : i + chunk])  # [s,N,3]
        best = min(best, float(np.linalg.norm(pg - pe[None], axis=2).max(1).min()))
    return best


def mspd(R_est, t_est, R_gt, t_gt, K: np.ndarray, pts: np.ndarray, syms, chunk: int = 64) -> float:
    """Maximum Symmetry-aware Projection Distance [Hodan20]:
    ``e = min_{S in S_M} max_{x in V_M} || proj(R_est x + t_est) - proj(R_gt (S x) + t_gt) ||`` (px).
    (The BOP'19 score multiplies this by 640 / image width before thresholding; see bop_ar.)
    """
    syms = as_symmetry_array(syms)
    K = np.asarray(K, np.float64).reshape(3, 3)
    ue = project_points(pts, K, R_est, t_est)  # [N,2]
    best = np.inf
    for i in range(0, len(syms), chunk):
        pg = _sym_gt_points(pts, R_gt, t_gt, syms[i : i + chunk]) @ K.T  # [s,N,3]
        ug = pg[..., :2] / pg[..., 2:3]
        best = min(best, float(np.linalg.norm(ug - ue[None], axis=2).max(1).min()))
    return best


# ------------------------------------------------------------------------------------------------ VSD


def depth_to_distance(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth image (z, mm) -> distance image (|| 3D point ||, mm): ``d = z * sqrt(1 + x'^2 + y'^2)`` with
    ``x' = (u - cx) / fx``, ``y' = (v - cy) / fy`` (BOP misc.depth_im_to_dist_im_fast). 0 stays 0."""
    K = np.asarray(K, np.float64).reshape(3, 3)
    h, w = depth.shape
    xs = (np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]
    ys = (np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]
    return depth.astype(np.float64) * np.sqrt(1.0 + xs[None, :] ** 2 + ys[:, None] ** 2)


def visibility_mask(dist_test: np.ndarray, dist_model: np.ndarray, delta: float) -> np.ndarray:
    """Visibility of a rendered model in a test image, BOP'19 mode [Hodan20]: a model pixel is visible
    if it has model depth and is not behind the test surface by more than ``delta``, or the test depth is
    missing there: ``(d_model > 0) & ((d_model - d_test <= delta) | (d_test == 0))``."""
    return (dist_model > 0) & ((dist_model - dist_test <= delta) | (dist_test == 0))


RenderFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``render_fn(R [3,3], t [3] mm) -> depth [H,W] mm`` (0 = no surface) for ONE object, at the test
image's size and intrinsics (bind obj_id / K / size with a closure or functools.partial)."""


def vsd(
    R_est,
    t_est,
    R_gt,
    t_gt,
    depth_test: np.ndarray,
    K: np.ndarray,
    render_fn: RenderFn,
    delta: float,
    taus: Sequence[float],
    normalized_by_diameter: bool = True,
    diameter: float | None = None,
    depth_gt: np.ndarray | None = None,
) -> list[float]:
    """Visible Surface Discrepancy with the step cost [Hodan18], BOP'19 visibility [Hodan20]:

    ``e_tau = (sum_{p in V_e n V_g} [|D_e(p) - D_g(p)| >= tau] + |V_e u V_g| - |V_e n V_g|) / |V_e u V_g|``

    on distance images D (:func:`depth_to_distance`) of the model rendered in the estimated / GT pose;
    V_g = visibility of the GT rendering against the test depth, V_e = visibility of the estimate plus
    (V_g & D_e > 0) (BOP estimate_visib_mask_est). With ``normalized_by_diameter`` the depth differences
    are divided by the diameter, so ``taus`` are fractions of it (BOP'19: 0.05..0.5). An empty union
    gives e = 1. Returns one error per tau.

    ``render_fn`` is injected (see :data:`RenderFn`); ``depth_test`` is in mm. ``depth_gt``: the GT
    pose's rendered depth when the caller already has it (it is then not rendered again).
    """
    if normalized_by_diameter and not diameter:
        raise ValueError("vsd: normalized_by_diameter needs the object diameter")
    dist_test = depth_to_distance(np.asarray(depth_test), K)
    dist_est = depth_to_distance(np.asarray(render_fn(*_pose(R_est, t_est))), K)
    if depth_gt is None:
        depth_gt = render_fn(*_pose(R_gt, t_gt))
    dist_gt = depth_to_distance(np.asarray(depth_gt), K)
    visib_gt = visibility_mask(dist_test, dist_gt, delta)
    visib_est = visibility_mask(dist_test, dist_est, delta) | (visib_gt & (dist_est > 0))
    inter = visib_gt & visib_est
    n_union = int((visib_gt | visib_est).sum())
    if n_union == 0:
        return [1.0] * len(taus)
    n_comp = n_union - int(inter.sum())
    diffs = np.abs(dist_gt[inter] - dist_est[inter])
    if normalized_by_diameter:
        diffs = diffs / float(diameter)
    return [float((int((diffs >= tau).sum()) + n_comp) / n_union) for tau in taus]


# ------------------------------------------------------------------------------------------------ AUC


def auc_posecnn(errors: Sequence[float], max_error: float = 100.0) -> float:
    """Area under the accuracy-threshold curve of ADD(-S), PoseCNN / YCB-Video style [Xiang18]
    (the YCB-Video toolbox ``VOCap``), as a fraction in [0, 1] (x100 for percent).

    Errors are sorted; the accuracy at the k-th smallest error is k/n with n = ALL errors (misses are
    ``inf`` and stay in n); errors above ``max_error`` are dropped from the curve. With
    ``rec = [0, e_1..e_m, max_error]`` and ``acc = [0, 1/n..m/n, m/n]`` made monotone (running max) the
    area is ``sum_i (rec_i - rec_{i-1}) * acc_i`` (right-endpoint accuracy of each step), normalised by
    ``max_error`` (the YCB toolbox's "x10" for errors in m with max 0.1 m). Not the mean of thresholds.

    Example: errors [10, 20, 30, inf] mm, max 100 mm ->
    (10*.25 + 10*.5 + 10*.75 + 70*.75) / 100 = 0.675.
    """
    e = np.sort(np.asarray(list(errors), dtype=np.float64))
    n = len(e)
    if n == 0:
        return 0.0
    acc = np.arange(1, n + 1, dtype=np.float64) / n
    keep = e <= max_error
    if not keep.any():
        return 0.0
    rec = np.concatenate([[0.0], e[keep], [max_error]])
    pre = np.concatenate([[0.0], acc[keep], [acc[keep][-1]]])
    pre = np.maximum.accumulate(pre)
    i = np.nonzero(rec[1:] != rec[:-1])[0] + 1
    return float(np.sum((rec[i] - rec[i - 1]) * pre[i]) / max_error)
