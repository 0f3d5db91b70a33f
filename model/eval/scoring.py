"""Scoring of pose estimates against ground truth for ``crt6d eval``: pairing estimates with GT
targets, the ADD-type metrics (ADD(-S)@k, AUC of ADD(-S) up to 10 cm, n deg n cm; overall, mean over
objects, per object), and the per-estimate BOP errors (MSSD, MSPD, VSD) turned into average recalls.
Pure functions of their inputs; the definitions are in :mod:`metrics` and :mod:`bop_ar`."""

from __future__ import annotations

import math
import sys
from collections import defaultdict
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from . import bop_ar, metrics
from .bop_ar import Estimate, GtPose

if TYPE_CHECKING:
    from .run import CropRequest, DepthRenderer, ObjectData, Predictions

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


def add_type_metrics(pairs, objs: "dict[int, ObjectData]") -> dict:
    """ADD(-S)@k, AUC ADD(-S) 10 cm, n deg n cm — overall (pooled), mean over objects, per object."""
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
        return b

    per = {o: block(d["err"], d["diam"], d["re"], d["te"]) for o, d in sorted(per_obj.items())}
    all_ = {k: [v for d in per_obj.values() for v in d[k]] for k in ("err", "diam", "re", "te")}
    overall = block(all_["err"], all_["diam"], all_["re"], all_["te"]) if pairs else {}
    mean = {k: round(float(np.mean([p[k] for p in per.values()])), 4) for k in overall if k != "n"} if per else {}
    return {"overall": overall, "mean_over_objects": mean, "per_object": per}


def _spheres_overlap_2d(t_e, t_g, radius: float, K) -> bool:
    """Whether the projections of the object's bounding spheres in the two poses may overlap (the BOP
    toolkit's shortcut: if the silhouettes cannot overlap, V_e n V_g is empty and VSD = 1 without
    rendering). The disc radius f r / z underestimates an off-axis sphere's image, so the test keeps a
    1.5x margin (it only decides whether to render, never the error); a sphere reaching z <= r counts
    as overlapping."""
    t_e, t_g = np.asarray(t_e, float).reshape(3), np.asarray(t_g, float).reshape(3)
    if t_e[2] <= radius or t_g[2] <= radius:
        return True
    f = float(np.asarray(K)[0, 0])
    pe, pg = t_e[:2] / t_e[2] * f, t_g[:2] / t_g[2] * f
    re_, rg_ = f * radius / t_e[2], f * radius / t_g[2]
    return bool(np.linalg.norm(pe - pg) < (re_ + rg_) * 1.5)


class IndexedEstimate(Estimate):
    """An Estimate that remembers its request index (to look up precomputed errors)."""

    def __init__(self, req: int, **kw) -> None:
        super().__init__(**kw)
        object.__setattr__(self, "req", req)


def bop_pair_errors(requests: "Sequence[CropRequest]", preds: "Predictions", gts_by_key: dict,
                    objs: dict[int, "ObjectData"], images: dict, renderer: "DepthRenderer | None",
                    taus=bop_ar.VSD_TAUS, delta=bop_ar.VSD_DELTA, progress: bool = False) -> dict:
    """BOP errors of every request vs every GT of its object in its image, for ALL iterations at once
    (image by image: the depth image is read and each GT rendered once):
    ``{(request index, gt_id): {"mssd": [T] mm, "mspd": [T] px x 640/width, "vsd": [T, n_tau]}}``."""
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
                e = {"mssd": [], "mspd": [], **({"vsd": []} if render else {})}
                for k in range(T):
                    R, t = preds.R[i, k], preds.t[i, k]
                    e["mssd"].append(metrics.mssd(R, t, g.R, g.t, ob.points, ob.symmetries))
                    e["mspd"].append(metrics.mspd(R, t, g.R, g.t, im.K, ob.points, ob.symmetries) * 640.0 / width)
                    if render is None:
                        continue
                    if not _spheres_overlap_2d(t, g.t, ob.diameter / 2, im.K):
                        e["vsd"].append([1.0] * len(taus))
                        continue
                    if g.gt_id not in gt_depth:
                        gt_depth[g.gt_id] = render(g.R, g.t)
                    d_gt = gt_depth[g.gt_id]
                    e["vsd"].append(metrics.vsd(R, t, g.R, g.t, depth, im.K, render, delta, taus, True,
                                                ob.diameter, depth_gt=d_gt))
                out[(i, g.gt_id)] = {n: np.asarray(v, np.float64) for n, v in e.items()}
    return out


def bop_metrics(estimates, gts, targets, objs, error_fn) -> dict:
    """AR_MSSD / AR_MSPD (/ AR_VSD, AR) in percent, overall and per object."""
    groups = bop_ar.build_groups(estimates, gts, targets, {o: ob.diameter for o, ob in objs.items()}, error_fn)
    ars = bop_ar.average_recalls(groups)
    out: dict = {"overall": {}, "per_object": defaultdict(dict)}
    for name in ("mssd", "mspd", "vsd", "ar"):
        if name not in ars:
            continue
        key = "ar" if name == "ar" else f"ar_{name}"
        out["overall"][key] = _pct(ars[name]["overall"])
        for o, v in ars[name]["per_object"].items():
            out["per_object"][o][key] = _pct(v)
    out["per_object"] = dict(sorted(out["per_object"].items()))
    return out


# ----------------------------------------------------------------------------------------- main
