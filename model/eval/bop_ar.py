"""BOP'19 average recall (AR_MSSD, AR_MSPD, AR_VSD) for the 6D localisation task [Hodan20].

Definitions (BOP challenge 2019-2023 rules, bop_toolkit ``eval_bop19_pose.py``, ``eval_calc_errors.py``,
``eval_calc_scores.py``, ``pose_matching.py``), implemented from the description, not the code:

- Targets: ``test_targets_bop19.json`` rows ``(scene_id, im_id, obj_id, inst_count)``. Per target only
  the ``inst_count`` best-scored estimates of that object in that image are evaluated; estimates of
  non-target objects are ignored.
- Valid GT (``visib_gt_min = -1``, the BOP'19 setting): per target, the ``inst_count`` most visible GT
  instances of that object in the image (by ``visib_fract``). Other GT instances of the object can still
  be matched (they absorb an estimate) but never count as hits or in the denominator.
- Errors are computed between each kept estimate and every GT instance of the same object in the image.
  MSSD in mm (thresholds ``k * diameter``, k = 0.05..0.5); MSPD in px multiplied by ``640 / image
  width`` (thresholds 5..50 px; equivalently thresholds x width/640); VSD with delta = 15 mm,
  tau = 0.05..0.5 (x diameter) and thresholds 0.05..0.5 — every (tau, threshold) pair is one score.
- Matching, per (image, object) and per threshold setting: estimates in decreasing score; each takes the
  not-yet-matched GT with the smallest error among those with error strictly below the threshold.
- Recall = matched valid GT / all valid GT, pooled over all instances of the dataset (not averaged per
  object or per image). AR_X = mean recall over X's threshold settings; AR = mean of the three.

The data is kept per (image, object) in :class:`MatchGroup`; :func:`average_recalls` turns a list of
groups into the ARs, overall and per object. ``build_groups`` wires estimates, GT and targets together
and calls an injected error function, so this module does no IO and no rendering itself.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "MSSD_THRESHOLDS",
    "MSPD_THRESHOLDS",
    "VSD_TAUS",
    "VSD_THRESHOLDS",
    "VSD_DELTA",
    "Estimate",
    "GtPose",
    "Target",
    "MatchGroup",
    "targets_from_gt",
    "select_top",
    "valid_gt_mask",
    "build_groups",
    "greedy_match",
    "recall",
    "average_recalls",
]

# The toolkit's values exactly (np.arange, so 0.15 is 0.15000000000000002): a threshold is compared
# with ``<`` and an error that lands on a rounded threshold would otherwise be decided differently.
MSSD_THRESHOLDS = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))  # x diameter
MSPD_THRESHOLDS = tuple(float(x) for x in np.arange(5, 51, 5))  # px at a 640-wide image
VSD_TAUS = MSSD_THRESHOLDS  # x diameter
VSD_THRESHOLDS = MSSD_THRESHOLDS
VSD_DELTA = 15.0  # mm


@dataclass(frozen=True)
class Estimate:
    """One pose estimate (a row of a BOP results file). R [3,3] row-major model->camera, t [3] mm."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = -1.0


@dataclass(frozen=True)
class GtPose:
    """One GT instance: ``gt_id`` = index in the image's scene_gt list; ``visib_fract`` may be None."""

    scene_id: int
    im_id: int
    gt_id: int
    obj_id: int
    R: np.ndarray
    t: np.ndarray
    visib_fract: float | None = None


@dataclass(frozen=True)
class Target:
    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


@dataclass
class MatchGroup:
    """Everything the scoring needs for one (scene, image, object).

    ``scores`` [E] of the kept estimates (sorted, decreasing); ``gt_valid`` [G] bool;
    ``errors[name]`` float [E, G] (MSSD in mm, MSPD normalised px) or [E, G, n_tau] (VSD);
    ``diameter`` mm (MSSD thresholds are relative to it).
    """

    scene_id: int
    im_id: int
    obj_id: int
    diameter: float
    scores: np.ndarray
    gt_valid: np.ndarray
    errors: dict[str, np.ndarray] = field(default_factory=dict)


def targets_from_gt(gts: Iterable[GtPose], visib_gt_min: float = 0.1) -> list[Target]:
    """Targets as BOP builds ``test_targets_bop19.json``: per (image, object) the number of GT
    instances with ``visib_fract >= visib_gt_min`` (instances without visibility info count)."""
    counts: dict[tuple[int, int, int], int] = defaultdict(int)
    for g in gts:
        if g.visib_fract is None or g.visib_fract >= visib_gt_min:
            counts[(g.scene_id, g.im_id, g.obj_id)] += 1
    return [Target(s, i, o, n) for (s, i, o), n in sorted(counts.items()) if n > 0]


def select_top(estimates: Iterable[Estimate], targets: Iterable[Target]) -> dict[tuple[int, int, int], list[Estimate]]:
    """Per target key (scene, im, obj): its ``inst_count`` best-scored estimates (stable for ties)."""
    by_key: dict[tuple[int, int, int], list[Estimate]] = defaultdict(list)
    for e in estimates:
        by_key[(e.scene_id, e.im_id, e.obj_id)].append(e)
    out = {}
    for t in targets:
        k = (t.scene_id, t.im_id, t.obj_id)
        ests = sorted(by_key.get(k, []), key=lambda e: -float(e.score))
        out[k] = ests[: t.inst_count]
    return out


def valid_gt_mask(gts: Sequence[GtPose], inst_count: int) -> np.ndarray:
    """BOP'19 (``visib_gt_min = -1``): the ``inst_count`` most visible of ``gts`` (one object, one
    image) are valid. Unknown visibility sorts as fully visible; ties keep gt_id order."""
    order = sorted(range(len(gts)), key=lambda i: -(1.0 if gts[i].visib_fract is None else gts[i].visib_fract))
    mask = np.zeros(len(gts), dtype=bool)
    mask[order[:inst_count]] = True
    return mask


ErrorFn = Callable[[Estimate, GtPose], Mapping[str, float | Sequence[float]]]
"""``error_fn(est, gt) -> {"mssd": mm, "mspd": px (already x 640/width), "vsd": [n_tau]}``
(any subset of the names; the same names for every pair)."""


def build_groups(
    estimates: Iterable[Estimate],
    gts: Iterable[GtPose],
    targets: Iterable[Target],
    diameters: Mapping[int, float],
    error_fn: ErrorFn,
) -> list[MatchGroup]:
    """One :class:`MatchGroup` per target: top-``inst_count`` estimates, valid-GT mask, and the error
    of every (estimate, GT of the same object in the image) pair from ``error_fn``."""
    targets = list(targets)
    gt_by_key: dict[tuple[int, int, int], list[GtPose]] = defaultdict(list)
    for g in gts:
        gt_by_key[(g.scene_id, g.im_id, g.obj_id)].append(g)
    top = select_top(estimates, targets)
    groups = []
    for t in targets:
        k = (t.scene_id, t.im_id, t.obj_id)
        g_list = sorted(gt_by_key.get(k, []), key=lambda g: g.gt_id)
        ests = top[k]
        errs: dict[str, list] = defaultdict(list)
        pair = [[error_fn(e, g) for g in g_list] for e in ests]
        names = sorted({n for row in pair for d in row for n in d})
        for name in names:
            errs[name] = np.asarray([[d[name] for d in row] for row in pair], dtype=np.float64)
            if errs[name].size == 0:
                errs[name] = errs[name].reshape(len(ests), len(g_list))
        groups.append(MatchGroup(
            scene_id=t.scene_id, im_id=t.im_id, obj_id=t.obj_id, diameter=float(diameters[t.obj_id]),
            scores=np.asarray([e.score for e in ests], dtype=np.float64),
            gt_valid=valid_gt_mask(g_list, t.inst_count), errors=dict(errs),
        ))
    return groups


def greedy_match(errors: np.ndarray, threshold: float) -> np.ndarray:
    """BOP matching for one group: ``errors`` [E, G] with estimates already in decreasing score order.
    Returns ``gt_of_est`` [E] (matched GT index or -1): each estimate in turn takes the unmatched GT
    with the smallest error among those strictly below ``threshold``."""
    n_e, n_g = errors.shape if errors.ndim == 2 else (0, 0)
    taken = np.zeros(n_g, dtype=bool)
    out = np.full(n_e, -1, dtype=np.int64)
    for i in range(n_e):
        e = np.where(taken, np.inf, errors[i])
        j = int(np.argmin(e)) if n_g else -1
        if j >= 0 and e[j] < threshold:
            out[i] = j
            taken[j] = True
    return out


def _group_hits(g: MatchGroup, name: str, threshold: float, tau_index: int | None,
                relative_to_diameter: bool) -> list[int]:
    """Indices of the valid GT of one group that its estimates match under one threshold setting."""
    if len(g.scores) == 0 or not len(g.gt_valid):
        return []
    err = g.errors[name]
    if tau_index is not None:
        err = err[..., tau_index]
    th = threshold * g.diameter if relative_to_diameter else threshold
    return [int(j) for j in greedy_match(err, th) if j >= 0 and g.gt_valid[j]]


def recall(groups: Sequence[MatchGroup], name: str, threshold: float, tau_index: int | None = None,
           relative_to_diameter: bool = False) -> tuple[dict[int, int], dict[int, int]]:
    """Hits and valid-GT counts per object for one error type and one threshold setting.

    ``relative_to_diameter``: the threshold is ``threshold * diameter`` (MSSD). ``tau_index`` selects
    the tau slice of a [E, G, n_tau] error (VSD). Returns ``(hits, totals)`` keyed by obj_id.
    """
    hits: dict[int, int] = defaultdict(int)
    totals: dict[int, int] = defaultdict(int)
    for g in groups:
        totals[g.obj_id] += int(g.gt_valid.sum())
        if len(g.scores) and len(g.gt_valid):  # objects with no estimate at all stay out of ``hits``
            hits[g.obj_id] += len(_group_hits(g, name, threshold, tau_index, relative_to_diameter))
    return dict(hits), dict(totals)


def matched_keys(groups: Sequence[MatchGroup], name: str, threshold: float,
                 relative_to_diameter: bool = False) -> tuple[set, set]:
    """The valid GT that :func:`recall` counts as hits, and all valid GT, as keys
    (scene_id, im_id, obj_id, j) with j the GT's position among that object's GT in the image (in
    gt_id order): the same keys for any two results files scored on one split."""
    hit, valid = set(), set()
    for g in groups:
        valid.update((g.scene_id, g.im_id, g.obj_id, int(j)) for j in np.flatnonzero(g.gt_valid))
        hit.update((g.scene_id, g.im_id, g.obj_id, j)
                   for j in _group_hits(g, name, threshold, None, relative_to_diameter))
    return hit, valid


def _ar(groups, name, settings) -> dict:
    """Mean recall over threshold settings [(threshold, tau_index, relative)], overall and per object;
    ``per_setting`` = the pooled recall of every setting, in the order given."""
    overall, per_obj = [], defaultdict(list)
    for th, tau_i, rel in settings:
        hits, totals = recall(groups, name, th, tau_i, rel)
        n = sum(totals.values())
        overall.append(sum(hits.values()) / n if n else 0.0)
        for o, tot in totals.items():
            if tot:
                per_obj[o].append(hits.get(o, 0) / tot)
    return {"overall": float(np.mean(overall)) if overall else 0.0,
            "per_object": {o: float(np.mean(v)) for o, v in sorted(per_obj.items())},
            "per_setting": [float(r) for r in overall]}


def average_recalls(
    groups: Sequence[MatchGroup],
    mssd_thresholds: Sequence[float] = MSSD_THRESHOLDS,
    mspd_thresholds: Sequence[float] = MSPD_THRESHOLDS,
    vsd_thresholds: Sequence[float] = VSD_THRESHOLDS,
    n_taus: int | None = None,
) -> dict[str, dict]:
    """``{"mssd"|"mspd"|"vsd": {"overall": AR, "per_object": {obj_id: AR}, "per_setting": [recall]},
    "ar": {...}}`` in [0, 1] for every error type present in the groups (``per_setting`` follows the
    thresholds given; for VSD tau-major: every threshold of tau 0, then of tau 1, ...). "ar" (the BOP score, mean of the three) is only
    given when all three are present; the per-object AR is likewise the mean of the per-object ARs.
    ``n_taus`` defaults to the VSD error's last dimension."""
    names = set()
    for g in groups:
        names |= set(g.errors)
    out: dict[str, dict] = {}
    if "mssd" in names:
        out["mssd"] = _ar(groups, "mssd", [(th, None, True) for th in mssd_thresholds])
    if "mspd" in names:
        out["mspd"] = _ar(groups, "mspd", [(th, None, False) for th in mspd_thresholds])
    if "vsd" in names:
        if n_taus is None:
            n_taus = next((g.errors["vsd"].shape[-1] for g in groups
                           if "vsd" in g.errors and g.errors["vsd"].ndim == 3), len(VSD_TAUS))
        out["vsd"] = _ar(groups, "vsd", [(th, ti, False) for ti in range(n_taus) for th in vsd_thresholds])
    if all(k in out for k in ("mssd", "mspd", "vsd")):
        objs = set(out["mssd"]["per_object"])
        out["ar"] = {
            "overall": float(np.mean([out[k]["overall"] for k in ("mssd", "mspd", "vsd")])),
            "per_object": {o: float(np.mean([out[k]["per_object"].get(o, 0.0) for k in ("mssd", "mspd", "vsd")]))
                           for o in sorted(objs)},
        }
    return out
