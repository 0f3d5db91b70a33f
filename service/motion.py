"""The tracker's motion model: an object's pose carried from one frame to the next by image flow.

:func:`propagate_pose` moves a tracked pose to the next frame without the network. Its points are
the object's surface samples where the posed model shows in the previous frame (visible by a coarse
z-buffer, not under another tracked object, on image structure, preferably away from the outline:
:func:`seed_points`); it follows them into the new frame with pyramidal Lucas-Kanade flow (kept only
where the backward flow returns within :attr:`FlowSettings.fb_px`) and solves the new pose from
those 2D-3D pairs with OpenCV's RANSAC PnP started at the old pose, refined by Levenberg-Marquardt
on the inliers. The inliers are followed on in the next frame (:class:`FlowPoints`), and new points
are seeded only when too few are left. It returns None when the object shows too few trackable
points or too few of them agree on one rigid motion: the caller then keeps the old pose.

The model points are the object set's surface samples (mm, model frame); poses map model to camera.
Everything here is pure: images in, a pose out.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np


@dataclasses.dataclass(frozen=True)
class FlowSettings:
    max_corners: int = 300  # surface points followed per object
    min_eig: float = 3e-5  # a point's least structure-tensor eigenvalue (cornerMinEigenVal, block 5) must exceed this
    reseed_below: int = 120  # fewer followed points than this: new ones from the pose join them
    min_gap_px: float = 3.0  # a new point this close to a followed one is not added
    visible_tol: float = 0.05  # a sample within this many diameters behind the z-buffer counts as visible
    min_points: int = 12  # fewer flowed corners (or PnP inliers) than this: no motion estimate
    min_inlier_share: float = 0.4  # of the flowed corners that PnP's inliers must be
    fb_px: float = 3.0  # forward-backward flow error a corner may have (px)
    ransac_px: float = 2.0  # PnP reprojection threshold (px)
    window: int = 11  # Lucas-Kanade window (px)
    levels: int = 3  # pyramid levels beyond the base
    max_rotation_deg: float = 30.0  # a larger frame-to-frame rotation is taken as a failure
    max_shift_diameters: float = 0.5  # a larger frame-to-frame translation (in object diameters) too


@dataclasses.dataclass(frozen=True)
class Motion:
    R: np.ndarray  # [3,3] the pose in the new frame
    t: np.ndarray  # [3] mm
    n_flowed: int  # corners that survived the flow check
    n_inliers: int  # of them, PnP's inliers
    reprojection_px: float  # median reprojection error of the inliers
    points: "FlowPoints | None" = None  # the inliers, where they are in the new frame: the next step follows them


def to_gray(image: np.ndarray) -> np.ndarray:
    """An RGB [H,W,3] (or already grey [H,W]) uint8 image as grey uint8."""
    if image.ndim == 2:
        return np.ascontiguousarray(image)
    return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)


def projected_box(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """The [x, y, w, h] box of ``points`` [M,3] (mm) posed by ``R``, ``t`` and projected with ``K``;
    None when a point lies at or behind the camera plane (no finite box)."""
    cam = points @ R.T + t
    z = cam[:, 2]
    if not np.all(np.isfinite(cam)) or np.any(z <= 1e-3):
        return None
    uv = cam @ K.T
    uv = uv[:, :2] / z[:, None]
    lo, hi = uv.min(0), uv.max(0)
    return np.array([lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1]], np.float64)


def project(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """``points`` [M,3] mm posed by (``R``, ``t``) and projected with ``K``: (uv [M,2] px, depth z [M] mm);
    None when a point is not finite or lies less than 1 mm in front of the camera."""
    cam = points @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)
    z = cam[:, 2]
    if not np.all(np.isfinite(cam)) or np.any(z <= 1.0):
        return None
    uv = cam @ np.asarray(K, np.float64).T
    return uv[:, :2] / z[:, None], z


def _zbuffer(uv: np.ndarray, z: np.ndarray, width: int, height: int, cell: int) -> tuple[np.ndarray, np.ndarray] | None:
    gw, gh = (width + cell - 1) // cell, (height + cell - 1) // cell
    gx = np.floor((uv[:, 0] + 0.5) / cell).astype(np.int64)
    gy = np.floor((uv[:, 1] + 0.5) / cell).astype(np.int64)
    ok = (gx >= 0) & (gx < gw) & (gy >= 0) & (gy < gh)
    if not np.any(ok):
        return None
    depth = np.full(gh * gw, np.inf, np.float32)
    np.minimum.at(depth, gy[ok] * gw + gx[ok], z[ok].astype(np.float32))
    depth = depth.reshape(gh, gw)
    filled = np.isfinite(depth)
    kernel = np.ones((3, 3), np.uint8)
    closed = cv2.morphologyEx(filled.astype(np.uint8), cv2.MORPH_CLOSE, kernel).astype(bool)
    # a hole's depth: the nearest surface around it (the 3x3 minimum)
    near = cv2.erode(np.where(filled, depth, np.float32(1e9)), kernel)
    depth = np.where(filled, depth, np.where(closed, near, np.inf)).astype(np.float32)
    depth[depth >= 1e9] = np.inf
    return depth, np.isfinite(depth)


def surface_depth(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int,
                  cell: int) -> tuple[np.ndarray, np.ndarray] | None:
    """A coarse z-buffer of the posed model: (depth [h,w] in mm on a grid of ``cell`` px, inf where no
    surface; the grid's mask [h,w] bool), with interior holes between the sparse samples closed.
    None when the model is not in front of the camera."""
    proj = project(points, R, t, K)
    return None if proj is None else _zbuffer(*proj, width, height, cell)


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """The angle (degrees) of the rotation that takes ``Ra`` [3,3] to ``Rb`` [3,3]."""
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1.0) / 2.0, -1.0, 1.0))))


@dataclasses.dataclass(frozen=True)
class FlowPoints:
    """Surface points followed from frame to frame: ``model`` [P,3] mm (model frame) and where they are
    in the last frame, ``uv`` [P,2] px. Keeping them (instead of re-projecting the pose every frame)
    keeps a pose's error from feeding back into which image content stands for which model point."""

    model: np.ndarray
    uv: np.ndarray


def structure_map(gray: np.ndarray) -> np.ndarray:
    """The least eigenvalue of the structure tensor at every pixel (5 px blocks): where flow is
    well-posed."""
    return cv2.cornerMinEigenVal(gray, 5)


def seed_points(gray: np.ndarray, K: np.ndarray, points: np.ndarray, R: np.ndarray, t: np.ndarray,
                diameter: float, settings: FlowSettings = FlowSettings(),
                occluders: np.ndarray | None = None, structure: np.ndarray | None = None) -> FlowPoints | None:
    """The object's trackable surface samples in ``gray`` at pose (``R``, ``t``): visible (a coarse
    z-buffer of the posed samples; not under ``occluders``), preferably away from the outline, and on
    image structure (the least eigenvalue of the structure tensor, strongest first). None when fewer
    than ``settings.min_points``. ``structure``: :func:`structure_map` of ``gray``, when the caller has it."""
    h, w = gray.shape[:2]
    proj = project(points, R, t, K)
    if proj is None:
        return None
    uv, z = proj
    extent = uv.max(0) - uv.min(0)
    area = max(float(extent[0] * extent[1]), 1.0)
    cell = int(np.clip(round(1.5 * np.sqrt(area / max(len(points) / 2, 1))), 2, 16))
    zb = _zbuffer(uv, z, w, h, cell)
    if zb is None:
        return None
    depth, grid = zb
    mask = cv2.resize(grid.astype(np.uint8), (grid.shape[1] * cell, grid.shape[0] * cell),
                      interpolation=cv2.INTER_NEAREST)[:h, :w]
    if occluders is not None:
        mask[occluders] = 0
    gx = np.clip(np.floor((uv[:, 0] + 0.5) / cell).astype(np.int64), 0, depth.shape[1] - 1)
    gy = np.clip(np.floor((uv[:, 1] + 0.5) / cell).astype(np.int64), 0, depth.shape[0] - 1)
    inside = (uv[:, 0] >= 2) & (uv[:, 0] <= w - 3) & (uv[:, 1] >= 2) & (uv[:, 1] <= h - 3)
    visible = inside & (z <= depth[gy, gx] + settings.visible_tol * diameter)
    eig = structure if structure is not None else structure_map(gray)
    ix = np.clip(np.round(uv[:, 0]).astype(int), 0, w - 1)
    iy = np.clip(np.round(uv[:, 1]).astype(int), 0, h - 1)
    # first the samples whose flow window lies on the object, away from its outline (the background
    # behind an outline moves otherwise); the whole silhouette only when those are too few
    for margin in (settings.window // 2, 0):
        m = mask if margin == 0 else cv2.erode(mask, np.ones((2 * margin + 1, 2 * margin + 1), np.uint8))
        cand = np.nonzero(visible & (m[iy, ix] > 0))[0]
        score = eig[iy[cand], ix[cand]]
        order = np.argsort(-score)[: settings.max_corners]
        order = order[score[order] > settings.min_eig]
        if len(order) >= settings.min_points:
            idx = cand[order]
            return FlowPoints(model=np.asarray(points[idx], np.float64), uv=uv[idx].astype(np.float32))
    return None


def propagate_pose(prev_gray: np.ndarray, gray: np.ndarray, K_prev: np.ndarray, K: np.ndarray,
                   points: np.ndarray, R: np.ndarray, t: np.ndarray, diameter: float,
                   settings: FlowSettings = FlowSettings(), occluders: np.ndarray | None = None,
                   followed: FlowPoints | None = None, structure: np.ndarray | None = None) -> Motion | None:
    """The pose (``R`` [3,3], ``t`` [3] mm) of an object in ``prev_gray`` carried into ``gray`` by flow.

    ``points`` [M,3] mm: surface samples of the object's model; ``K_prev``/``K``: the two frames'
    intrinsics; ``diameter`` mm. ``occluders`` (optional [H,W] bool): pixels of the previous frame
    where something else lies in front of this object (no point is taken there). ``followed``: the
    points the last step kept (:attr:`Motion.points`); with fewer than :attr:`FlowSettings.reseed_below`
    of them, new ones are seeded from the pose (:func:`seed_points`). -> :class:`Motion` or None (too few
    trackable points, no consistent rigid motion, or an implausible jump). ``structure``: the
    previous frame's :func:`structure_map`, shared by its objects."""
    h, w = prev_gray.shape[:2]
    if gray.shape[:2] != (h, w):
        return None
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).reshape(3)
    if followed is None or len(followed.uv) < settings.reseed_below:
        # top up: the points still followed keep their surface points, new ones join them
        seeded = seed_points(prev_gray, K_prev, points, R, t, diameter, settings, occluders, structure)
        if seeded is not None and followed is not None and len(followed.uv):
            gap = np.linalg.norm(seeded.uv[:, None, :] - followed.uv[None, :, :], axis=2).min(1)
            new = gap > settings.min_gap_px
            followed = FlowPoints(model=np.concatenate([followed.model, seeded.model[new]]),
                                  uv=np.concatenate([followed.uv, seeded.uv[new]]).astype(np.float32))
        elif seeded is not None:
            followed = seeded
        if followed is None:
            return None
    model, p0 = followed.model, np.ascontiguousarray(followed.uv, np.float32)
    lk = dict(winSize=(settings.window, settings.window), maxLevel=settings.levels,
              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev_gray, gray, p0, None, **lk)
    if p1 is None:
        return None
    pb, st2, _ = cv2.calcOpticalFlowPyrLK(gray, prev_gray, p1, None, **lk)
    fb = np.linalg.norm(pb - p0, axis=1)
    good = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < settings.fb_px)
    good &= (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
    if int(good.sum()) < settings.min_points:
        return None
    model, p1 = model[good], p1[good]
    rvec0, _ = cv2.Rodrigues(R)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        model, p1.astype(np.float64), np.asarray(K, np.float64), None, rvec0.copy(), t.reshape(3, 1).copy(),
        useExtrinsicGuess=True, iterationsCount=100, reprojectionError=settings.ransac_px, confidence=0.99,
        flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or inliers is None:
        return None
    inl = inliers.ravel()
    if len(inl) < max(settings.min_points, settings.min_inlier_share * len(p1)):
        return None
    rvec, tvec = cv2.solvePnPRefineLM(model[inl], p1[inl].astype(np.float64), np.asarray(K, np.float64), None,
                                      rvec, tvec)
    R1, _ = cv2.Rodrigues(rvec)
    t1 = tvec.reshape(3)
    if not (np.all(np.isfinite(R1)) and np.all(np.isfinite(t1))) or t1[2] <= 1.0:
        return None
    if rotation_angle_deg(R, R1) > settings.max_rotation_deg or np.linalg.norm(t1 - t) > settings.max_shift_diameters * diameter:
        return None
    proj, _ = cv2.projectPoints(model[inl], rvec, tvec, np.asarray(K, np.float64), None)
    err = np.linalg.norm(proj.reshape(-1, 2) - p1[inl], axis=1)
    return Motion(R=R1, t=t1, n_flowed=int(len(p1)), n_inliers=int(len(inl)), reprojection_px=float(np.median(err)),
                  points=FlowPoints(model=model[inl], uv=p1[inl]))


def occluder_masks(points: list[np.ndarray], poses: list[tuple[np.ndarray, np.ndarray]], K: np.ndarray,
                   width: int, height: int, cell: int = 4) -> list[np.ndarray]:
    """Per object, the [H,W] bool pixels where another of the posed objects lies in front of it
    (z-buffers of every object's surface samples on a ``cell`` px grid)."""
    grids = []
    for pts, (R, t) in zip(points, poses):
        zb = surface_depth(np.asarray(pts, np.float64), np.asarray(R, np.float64), np.asarray(t, np.float64),
                           K, width, height, cell)
        grids.append(None if zb is None else zb[0])
    out = []
    for i, gi in enumerate(grids):
        if gi is None:
            out.append(np.zeros((height, width), bool))
            continue
        front = np.zeros(gi.shape, bool)
        for j, gj in enumerate(grids):
            if j != i and gj is not None:
                front |= gj < gi
        full = cv2.resize(front.astype(np.uint8), (gi.shape[1] * cell, gi.shape[0] * cell),
                          interpolation=cv2.INTER_NEAREST)[:height, :width]
        out.append(cv2.dilate(full, np.ones((5, 5), np.uint8)).astype(bool))
    return out
