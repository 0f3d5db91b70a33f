"""Scoring of pose estimates against ground truth for ``crt6d eval``: pairing estimates with GT
targets, the ADD-type metrics (ADD(-S)@k, AUC of ADD(-S) up to 10 cm, n deg n cm; overall, mean over
objects, per object), and the per-estimate BOP errors (MSSD, MSPD, ADD(-S), VSD, with the BOP
toolkit's shortcuts) turned into average recalls (:func:`bop_scores`, shared by ``crt6d eval`` and
``crt6d score``). Pure functions of their inputs; the definitions are in :mod:`metrics` and :mod:`bop_ar`."""

from __future__ import annotations

import math
import sys
from collections import defaultdict
from collections.abc import Sequence
from collections.abc import Callable

import numpy as np

from . import bop_ar, metrics, significance
from .bop_ar import Estimate, GtPose

from .types import CropRequest, ObjectData, Predictions

ADD_FACTORS = (0.02, 0.05, 0.1)
DEG_CM = ((2, 2), (5, 5))
AUC_MAX_MM = 100.0


def pair_estimates(groups_est: dict, groups_gt: dict, objs: "dict[int, ObjectData]") -> list[tuple[GtPose, Estimate | None, float]]:
    """Pair each valid GT with at most one estimate for the ADD-type metrics. Estimates that carry a
    ``gt_id`` (GT boxes) are paired with it; otherwise, per (image, object), estimates in decreasing
    score each take the unpaired valid GT with the smallest ADD(-S). Returns (gt, est|None, add_s)."""
    out = []
    for key, gts in groups_gt.items():
        ests = groups_est.get(key, [])
        ob = objs[key[2]]
        by_gt = {e_gt: e for e, e_gt in ests if e_gt is not None}
        free = [e for e, e_gt in ests if e_gt is None]
        taken = set()
        pairs: dict[int, tuple[Estimate, float]] = {}
        for g in gts:
            if g.gt_id in by_gt:
                e = by_gt[g.gt_id]
                pairs[g.gt_id] = (e, metrics.add_s_auto(e.R, e.t, g.R, g.t, ob.points, ob.symmetric))
        for e in sorted(free, key=lambda e: -e.score):
            cands = [(metrics.add_s_auto(e.R, e.t, g.R, g.t, ob.points, ob.symmetric), g.gt_id)
                     for g in gts if g.gt_id not in pairs and g.gt_id not in taken]
            if cands:
                err, gid = min(cands)
                taken.add(gid)
                pairs[gid] = (e, err)
        for g in gts:
            e, err = pairs.get(g.gt_id, (None, math.inf))
            out.append((g, e, err))
    return out


def _pct(x: float) -> float:
    return round(100.0 * float(x), 4)


CEILING_FACTOR = 0.1
CEILING_KEYS = ("as_estimated", "true_depth", "true_translation", "true_rotation", "depth_within")


def error_ceilings(pairs, objs: "dict[int, ObjectData]", factor: float = CEILING_FACTOR) -> dict:
    """Which part of the pose fails the targets: ADD(-S)@``factor``·d of the same estimates with one
    part replaced by the ground truth, pooled over ``pairs`` (from :func:`pair_estimates`).

    ``true_depth``: t scaled along its own ray to the true t_z (rotation and image position kept);
    ``true_translation``: t replaced by the true t; ``true_rotation``: R replaced by the true R. Also
    ``depth_within``: |t_z - t_z,gt| alone under ``factor``·d, and ``median_depth_error``: the median of
    |t_z / t_z,gt - 1| over the targets with an estimate (the others count as misses, and are left out
    of the median). Percentages; ``n`` targets."""
    hits = defaultdict(int)
    rel = []
    for g, e, err in pairs:
        ob = objs[g.obj_id]
        lim = factor * ob.diameter
        if e is None:
            continue
        t = np.asarray(e.t, np.float64)
        hits["as_estimated"] += err < lim
        if t[2] > 0:  # else no point of the ray lies in front of the camera: a miss
            hits["true_depth"] += metrics.add_s_auto(e.R, t * (g.t[2] / t[2]), g.R, g.t, ob.points, ob.symmetric) < lim
        hits["true_translation"] += metrics.add_s_auto(e.R, g.t, g.R, g.t, ob.points, ob.symmetric) < lim
        hits["true_rotation"] += metrics.add_s_auto(g.R, t, g.R, g.t, ob.points, ob.symmetric) < lim
        hits["depth_within"] += abs(float(t[2]) - float(g.t[2])) < lim
        rel.append(abs(float(t[2]) / float(g.t[2]) - 1.0))
    n = len(pairs)
    out = {k: _pct(hits[k] / max(n, 1)) for k in CEILING_KEYS}
    out["median_depth_error"] = _pct(np.median(rel)) if rel else None
    out["factor"] = factor
    out["n"] = n
    return out


def add_type_metrics(pairs, objs: "dict[int, ObjectData]") -> dict:
    """ADD(-S)@k, AUC ADD(-S) 10 cm, n deg n cm — overall (pooled), mean over objects, per object;
    ``add_s_0.1d_ci95``: the 95 % Wilson interval of ADD(-S)@0.1d (overall and per object)."""
    per_obj: dict[int, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for g, e, err in pairs:
        d = per_obj[g.obj_id]
        d["err"].append(err)
        d["diam"].append(objs[g.obj_id].diameter)
        if e is None:
            d["re"].append(math.inf)
            d["te"].append(math.inf)
        else:
            d["re"].append(metrics.re(e.R, g.R))
            d["te"].append(metrics.te(e.t, g.t))

    def block(err, diam, re_, te_) -> dict:
        err, diam, re_, te_ = (np.asarray(v, np.float64) for v in (err, diam, re_, te_))
        n = max(len(err), 1)
        b = {f"add_s_{k:g}d": _pct((err < k * diam).sum() / n) for k in ADD_FACTORS}
        b["auc_add_s_10cm"] = _pct(metrics.auc_posecnn(err, AUC_MAX_MM))
        for deg, cm in DEG_CM:
            b[f"{deg}deg{cm}cm"] = _pct(((re_ < deg) & (te_ < 10.0 * cm)).sum() / n)
        b["n"] = int(len(err))
        lo, hi = significance.wilson_interval(int((err < 0.1 * diam).sum()), len(err))
        b["add_s_0.1d_ci95"] = [_pct(lo), _pct(hi)]
        return b

    per = {o: block(d["err"], d["diam"], d["re"], d["te"]) for o, d in sorted(per_obj.items())}
    all_ = {k: [v for d in per_obj.values() for v in d[k]] for k in ("err", "diam", "re", "te")}
    overall = block(all_["err"], all_["diam"], all_["re"], all_["te"]) if pairs else {}
    mean = {k: round(float(np.mean([p[k] for p in per.values()])), 4) for k in overall
            if k != "n" and not k.endswith("_ci95")} if per else {}
    return {"overall": overall, "mean_over_objects": mean, "per_object": per}


def spheres_may_overlap(t_e, t_g, radius: float) -> bool:
    """The BOP toolkit's approximate test of whether the images of the object's bounding spheres
    (``radius`` = diameter / 2) in two poses overlap (misc.overlapping_sphere_projections): the centres
    projected to the normalised image plane (x/z, y/z) must be closer than ``radius (1/z_e + 1/z_g)``;
    a centre at z = 0 never overlaps. Where they do not, the toolkit sets VSD = 1 for every tau without
    rendering. That is part of what its score is, so it is followed here as is."""
    t_e, t_g = np.asarray(t_e, float).reshape(3), np.asarray(t_g, float).reshape(3)
    if t_e[2] == 0 or t_g[2] == 0:
        return False
    dist = float(np.linalg.norm(t_e[:2] / t_e[2] - t_g[:2] / t_g[2]))
    return dist < radius * (1.0 / t_e[2] + 1.0 / t_g[2])


def bop_pose_errors(R, t, g: GtPose, ob: "ObjectData", K, width: float) -> dict[str, float]:
    """The toolkit's errors of one estimate (R, t) against one GT (eval_calc_errors.py), on the
    object's evaluation points (``ob.points``: the models_eval vertices when scoring as BOP does):

    - ``mssd`` (mm) and ``ad`` (mm; ADD-S for symmetric objects, ADD otherwise) are ``inf`` when the
      centres are at least one diameter apart (``||t - t_gt|| >= diameter``: the toolkit's
      bounding-sphere shortcut; no threshold of either score reaches that far);
    - ``mspd`` (px) is never cut short and is multiplied by ``640 / width`` (BOP'19 thresholds are
      5..50 px at a 640-pixel-wide image).
    """
    far = float(np.linalg.norm(np.asarray(t, float).reshape(3) - np.asarray(g.t, float).reshape(3))) >= ob.diameter
    return {
        "mssd": math.inf if far else metrics.mssd(R, t, g.R, g.t, ob.points, ob.symmetries),
        "mspd": metrics.mspd(R, t, g.R, g.t, K, ob.points, ob.symmetries) * 640.0 / float(width),
        "ad": math.inf if far else metrics.add_s_auto(R, t, g.R, g.t, ob.points, ob.symmetric),
    }


class IndexedEstimate(Estimate):
    """An Estimate that remembers its request index (to look up precomputed errors)."""

    def __init__(self, req: int, **kw) -> None:
        super().__init__(**kw)
        object.__setattr__(self, "req", req)


def pair_requests(requests: "Sequence[CropRequest]", R: np.ndarray, t: np.ndarray, groups_gt: dict,
                  objs: "dict[int, ObjectData]") -> list[tuple[GtPose, Estimate | None, float]]:
    """:func:`pair_estimates` for one pose per crop request: R [N,3,3], t [N,3] mm, the request's own
    score (the estimates' ``req`` is the request index)."""
    ests = defaultdict(list)
    for i, r in enumerate(requests):
        e = IndexedEstimate(i, scene_id=r.scene_id, im_id=r.im_id, obj_id=r.obj_id, score=r.score, R=R[i], t=t[i],
                            time=0.0)
        ests[(r.scene_id, r.im_id, r.obj_id)].append((e, r.gt_id))
    return pair_estimates(ests, groups_gt, objs)


def bop_pair_errors(requests: "Sequence[CropRequest]", preds: "Predictions", gts_by_key: dict,
                    objs: dict[int, "ObjectData"], images: dict, renderer: "Callable | None",
                    taus=bop_ar.VSD_TAUS, delta=bop_ar.VSD_DELTA, progress: bool = False) -> dict:
    """BOP errors (:func:`bop_pose_errors`, VSD with a renderer) of every request vs every GT of its
    object in its image, for ALL iterations at once (image by image: the depth image is read and each
    GT rendered once): ``{(request index, gt_id): {"mssd": [T] mm, "mspd": [T] px x 640/width,
    "ad": [T] mm, "vsd": [T, n_tau]}}``. ``crt6d eval`` and ``crt6d score`` both get their errors here."""
    T = preds.R.shape[1]
    by_image = defaultdict(list)
    for i, r in enumerate(requests):
        by_image[(r.scene_id, r.im_id)].append(i)
    out = {}
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    keys = sorted(by_image)
    it = tqdm(keys, desc="BOP errors", unit="img", disable=not progress, file=sys.stderr) if tqdm else keys
    for key in it:
        im = images[key]
        width, height = preds.image_size.get(key, (640, 480))
        depth = None
        gt_depth: dict[int, np.ndarray] = {}
        if renderer is not None:
            depth = im.load_depth()
            height, width = depth.shape
        for i in by_image[key]:
            r = requests[i]
            ob = objs[r.obj_id]
            render = renderer(r.obj_id, im.K, width, height) if renderer is not None else None
            for g in gts_by_key.get((r.scene_id, r.im_id, r.obj_id), []):
                e = {"mssd": [], "mspd": [], "ad": [], **({"vsd": []} if render else {})}
                for k in range(T):
                    R, t = preds.R[i, k], preds.t[i, k]
                    for n, v in bop_pose_errors(R, t, g, ob, im.K, width).items():
                        e[n].append(v)
                    if render is None:
                        continue
                    if not spheres_may_overlap(t, g.t, ob.diameter / 2):
                        e["vsd"].append([1.0] * len(taus))
                        continue
                    if g.gt_id not in gt_depth:
                        gt_depth[g.gt_id] = render(g.R, g.t)
                    d_gt = gt_depth[g.gt_id]
                    e["vsd"].append(metrics.vsd(R, t, g.R, g.t, depth, im.K, render, delta, taus, True,
                                                ob.diameter, depth_gt=d_gt))
                out[(i, g.gt_id)] = {n: np.asarray(v, np.float64) for n, v in e.items()}
    return out


ADD_RECALL_FACTORS = (0.02, 0.05, 0.1)  # x diameter, the toolkit's "ad" thresholds


def _label(x: float) -> str:
    return f"{x:g}"


def bop_scores(estimates, gts, targets, objs: "dict[int, ObjectData]", error_fn, hit_keys: bool = False) -> dict:
    """The BOP'19 scores of a set of estimates as the toolkit reports them, fractions in [0, 1]: the one
    scoring path of ``crt6d eval`` (per iteration) and ``crt6d score``.

    ``error_fn(est, gt)`` gives the pair's errors (from :func:`bop_pair_errors`). Returns
    ``{"ar_mssd", "ar_mspd", "recall_mssd": {"0.05": r, ..}, "recall_mspd": {"5": r, ..},
    "recall_add_s": {"0.02": r, "0.05": r, "0.1": r}`` (the toolkit's "ad": ADD(-S) < k x diameter, BOP
    matching),
    ``"per_object": {obj_id: {"ar_mssd", "ar_mspd", "recall_add_s_0.1d", ...}}, "n_valid_gt"}``, plus
    ``"ar_vsd"``, ``"recall_vsd": {tau: {th: r}}`` and ``"ar"`` (mean of the three) with VSD errors.
    With ``hit_keys`` also ``"add_s_hit_keys": {"0.1": set of GT keys hit, ..}`` and ``"valid_gt_keys"``
    (keys of :func:`bop_ar.matched_keys`), for paired comparisons of two results files.
    """
    groups = bop_ar.build_groups(estimates, gts, targets, {o: ob.diameter for o, ob in objs.items()}, error_fn)
    ars = bop_ar.average_recalls(groups)
    out: dict = {}
    per_obj: dict[int, dict] = defaultdict(dict)
    for name in ("mssd", "mspd", "vsd", "ar"):
        if name in ars:
            key = "ar" if name == "ar" else f"ar_{name}"
            out[key] = ars[name]["overall"]
            for o, v in ars[name]["per_object"].items():
                per_obj[o][key] = v
    if "mssd" in ars:
        out["recall_mssd"] = dict(zip(map(_label, bop_ar.MSSD_THRESHOLDS), ars["mssd"]["per_setting"]))
    if "mspd" in ars:
        out["recall_mspd"] = dict(zip(map(_label, bop_ar.MSPD_THRESHOLDS), ars["mspd"]["per_setting"]))
    if "vsd" in ars:
        n_th = len(bop_ar.VSD_THRESHOLDS)
        r = ars["vsd"]["per_setting"]
        out["recall_vsd"] = {_label(tau): dict(zip(map(_label, bop_ar.VSD_THRESHOLDS), r[i * n_th:(i + 1) * n_th]))
                             for i, tau in enumerate(bop_ar.VSD_TAUS[: len(r) // n_th])}
    if any("ad" in g.errors for g in groups):
        out["recall_add_s"] = {}
        for k in ADD_RECALL_FACTORS:
            hits, totals = bop_ar.recall(groups, "ad", k, None, True)
            n = sum(totals.values())
            out["recall_add_s"][_label(k)] = sum(hits.values()) / n if n else 0.0
            for o, tot in totals.items():
                if tot:
                    per_obj[o][f"recall_add_s_{_label(k)}d"] = hits.get(o, 0) / tot
            if hit_keys:
                hit, valid = bop_ar.matched_keys(groups, "ad", k, True)
                out.setdefault("add_s_hit_keys", {})[_label(k)] = hit
                out["valid_gt_keys"] = valid
    out["per_object"] = dict(sorted(per_obj.items()))
    out["n_valid_gt"] = int(sum(int(g.gt_valid.sum()) for g in groups))
    return out


def bop_metrics(estimates, gts, targets, objs, error_fn) -> dict:
    """:func:`bop_scores` in percent for ``crt6d eval``'s summary: AR_MSSD / AR_MSPD (/ AR_VSD, AR)
    overall and per object, and the recall at every threshold (``per_threshold``)."""
    sc = bop_scores(estimates, gts, targets, objs, error_fn)
    ar_keys = ("ar_mssd", "ar_mspd", "ar_vsd", "ar")
    out: dict = {"overall": {k: _pct(sc[k]) for k in ar_keys if k in sc},
                 "per_object": {o: {k: _pct(v[k]) for k in ar_keys if k in v} for o, v in sc["per_object"].items()},
                 "per_threshold": {}}
    for name in ("mssd", "mspd"):
        if f"recall_{name}" in sc:
            out["per_threshold"][name] = {th: _pct(r) for th, r in sc[f"recall_{name}"].items()}
    if "recall_vsd" in sc:
        out["per_threshold"]["vsd"] = {tau: {th: _pct(r) for th, r in d.items()} for tau, d in sc["recall_vsd"].items()}
    return out


# ----------------------------------------------------------------------------------------- main
