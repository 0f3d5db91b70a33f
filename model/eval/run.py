"""``crt6d eval``: evaluate a checkpoint on a BOP split, for every refinement iteration.

    crt6d eval --checkpoint ckpt.safetensors --data /work/shared/lmo --split real-dev \\
        [--boxes gt|DETECTIONS.json] [--box-jitter 0.1] [--iterations N] [--batch 16] [--device cpu] \\
        [--out crt6d_lmo-realdev.csv] [--csv-per-iteration] [--models DIR] [--max-images N] [--no-vsd] \\
        [--json] [--summary FILE] [--no-progress] [--threads T]

What is measured (docs/architecture.md#evaluation; definitions in :mod:`metrics` and :mod:`bop_ar`), for iteration 0
(the coarse pose) up to N (the last refiner), per object and overall:

- ADD(-S) accuracy at 0.02 / 0.05 / 0.1 x diameter (ADD-S for symmetric objects), the AUC of ADD(-S)
  up to 10 cm (PoseCNN), 2 deg 2 cm and 5 deg 5 cm. Each valid GT target counts once; a target without
  an estimate is a miss (error inf). "overall" pools all instances; "mean_over_objects" averages the
  per-object numbers (the LM-O tables' convention).
- BOP'19 AR_MSSD, AR_MSPD, and AR_VSD when the split has depth and a depth renderer is available
  (else reported as unavailable with the reason), and their mean AR when all three exist.
- Ceilings: ADD(-S)@0.1d with the true depth (on the estimated ray), the true translation or the
  true rotation put into the estimates, the targets whose depth alone is within 0.1 d, and the median
  relative depth error (:func:`scoring.error_ceilings`): which part of the pose fails the targets.
- Hold from the truth (``hold_from_truth``, GT boxes, on by default, ``--no-hold`` skips it): a second
  pass that starts every crop from its exact true pose and counts per iteration the targets still
  within 0.1 d, with the median rotation and depth drift: whether a right start stays right.
- Confidence (``confidence``, with a checkpoint that has a verification head): per iteration the AUROC
  of the poses' confidence for ADD(-S)@0.1d hits, the expected calibration error (10 bins), the hit rate
  of the most confident quarter against all, the per-estimate confidences and hits (pool splits with
  ``python -m crt6d.model.eval.confidence``) and a reliability plot (``--reliability-png``, default
  beside ``--summary`` / ``--out``). The results CSV's ``score`` is then the confidence.
- Anytime refinement (``--until converged --min-update-deg D --min-update-mm M``): the served stopping
  rule; ``refinement`` records the mean steps, the stop reasons and the network's crops/s.

All numbers are percentages. Boxes: ``--boxes gt`` crops every valid target GT instance from its
``bbox_visib`` (optionally jittered, seeded; score 1), ``--boxes FILE`` uses a BOP-style detection file
``[{scene_id, image_id, category_id, bbox [x,y,w,h], score}]`` (per target, the ``inst_count``
best-scored detections). The JSON summary records which. Crops, precision and batching are the
served code's (:mod:`crt6d.model.inference`; crop box = 1.2 x max(w, h) of the box).

Targets: ``test_targets_bop19.json`` of the split (or its dataset root) when present, else built from
the GT like BOP does (instances with visib_fract >= 0.1). Object data for the metrics (points,
diameters, symmetries) are what the BOP toolkit scores with: the vertices of the dataset's
``models_eval/`` (else ``models/``) and their models_info.json, when those hold the checkpoint's
objects (diameters within 2%); else the checkpoint's surface samples, with continuous symmetries
re-discretised at BOP's step from the raw annotations it stores. ``--models DIR`` names the BOP
models folder to use. The BOP scores come from the same code as ``crt6d score``
(:func:`bop_errors`, :func:`scoring.bop_scores`), so the CSV this writes scores the same there.

The results CSV holds the final iteration (``--csv-per-iteration`` adds one file per iteration);
``time`` is this process's pose-estimation time per image (crop + network share, no detector, no IO).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crt6d.model.symmetry import symmetry_transforms

from . import bop_ar, metrics, results
from .bop_ar import GtPose, Target
from .types import CropRequest, ObjectData, Predictions  # noqa: F401  (run.CropRequest etc. stay importable)

from .scoring import (CEILING_KEYS, IndexedEstimate, add_type_metrics, bop_metrics, bop_pair_errors, error_ceilings,
                      pair_estimates, pair_requests)


# ----------------------------------------------------------------------------------------- inputs
@dataclass(frozen=True)
class EvalConfig:
    checkpoint: Path
    data: Path
    split: str | None
    boxes: str = "gt"
    box_jitter: float = 0.0
    seed: int = 0
    iterations: int | None = None
    batch: int = 16
    device: str = "cpu"
    precision: str = "auto"  # the inference core's rule (as crt6d serve)
    out: Path | None = None
    csv_per_iteration: bool = False
    models: Path | None = None
    max_images: int | None = None
    progress: bool = True
    vsd: str = "auto"  # auto | off
    init_gt_noise: tuple[float, float, float] | None = None  # (deg, crop sides, log-depth) sigmas
    hold: bool = True  # with GT boxes: also refine from the true pose ("a right start stays right")
    until: str = "all"  # anytime refinement as served: all | converged
    min_update_deg: float = 6.0  # the service's defaults (crt6d.service.core.DEFAULT_MIN_UPDATE_*)
    min_update_mm: float = 12.0
    reliability_png: Path | None = None  # the reliability plot (default: beside --summary / --out)
    summary_path: Path | None = None  # where main writes the JSON summary (places the default plot)


def jitter_bbox(bbox, f: float, rng: np.random.Generator) -> tuple[float, float, float, float]:
    """Dynamic-Zoom-In style jitter: centre moved by U(-f, f) x (w, h), size scaled by U(1-f, 1+f)."""
    x, y, w, h = (float(v) for v in bbox)
    if f <= 0:
        return (x, y, w, h)
    cx = x + w / 2 + rng.uniform(-f, f) * w
    cy = y + h / 2 + rng.uniform(-f, f) * h
    s = rng.uniform(1 - f, 1 + f)
    w2, h2 = max(w * s, 1.0), max(h * s, 1.0)
    return (cx - w2 / 2, cy - h2 / 2, w2, h2)


def load_detections(path: Path) -> list[dict]:
    """BOP-style detections ``[{scene_id, image_id, category_id, bbox [x,y,w,h], score}]``."""
    rows = json.loads(Path(path).read_text())
    if isinstance(rows, dict):  # {"scene/im": [...]} variants are not supported: say so clearly
        raise ValueError(f"{path}: expected a JSON list of detections [{{scene_id, image_id, category_id, bbox, score}}]")
    out = []
    for i, r in enumerate(rows):
        try:
            out.append({"scene_id": int(r["scene_id"]), "im_id": int(r.get("image_id", r.get("im_id"))),
                        "obj_id": int(r.get("category_id", r.get("obj_id"))),
                        "bbox": tuple(float(v) for v in r["bbox"]), "score": float(r.get("score", 1.0))})
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: detection {i} lacks scene_id/image_id/category_id/bbox ({e})") from None
    return out


def gt_requests(gts: Sequence[GtPose], valid: dict, bboxes: dict, jitter: float, seed: int) -> list[CropRequest]:
    """One crop per valid target GT instance, from its bbox_visib (jittered when ``jitter`` > 0)."""
    rng = np.random.default_rng(seed)
    out = []
    for g in gts:
        key = (g.scene_id, g.im_id, g.gt_id)
        if not valid.get(key):
            continue
        bb = bboxes.get(key)
        if bb is None or bb[2] <= 0 or bb[3] <= 0:
            continue  # no visible box: the target stays a miss
        out.append(CropRequest(g.scene_id, g.im_id, g.obj_id, jitter_bbox(bb, jitter, rng), 1.0, g.gt_id))
    return out


def detection_requests(dets: Sequence[dict], targets: Sequence[Target]) -> list[CropRequest]:
    """Per target, its ``inst_count`` best-scored detections (the only ones BOP scoring would use)."""
    by_key = defaultdict(list)
    for d in dets:
        by_key[(d["scene_id"], d["im_id"], d["obj_id"])].append(d)
    out = []
    for t in targets:
        ds = sorted(by_key.get((t.scene_id, t.im_id, t.obj_id), []), key=lambda d: -d["score"])
        for d in ds[: t.inst_count]:
            if d["bbox"][2] > 0 and d["bbox"][3] > 0:
                out.append(CropRequest(t.scene_id, t.im_id, t.obj_id, d["bbox"], d["score"], None))
    return out


# ----------------------------------------------------------------------------------------- objects
def objects_from_checkpoint(objects) -> dict[int, ObjectData]:
    """ObjectData from a crt6d ObjectSet; continuous symmetries re-discretised at BOP's 0.01 step
    from the raw ``symmetry_info`` when present (the training set uses a coarser step)."""
    out = {}
    info_list = list(getattr(objects, "symmetry_info", []) or [])
    for i, oid in enumerate(objects.obj_ids):
        info = info_list[i] if i < len(info_list) else {}
        if info:
            syms = symmetry_transforms(info)
        else:
            syms = np.asarray(objects.symmetries[i], np.float64).reshape(-1, 4, 4)
        out[int(oid)] = ObjectData(int(oid), objects.names[i], float(objects.diameters[i]),
                                   np.asarray(objects.model_points[i], np.float64), syms)
    return out


def eval_models_dir(ds) -> Path | None:
    """The models the BOP toolkit scores with: the dataset's ``models_eval/`` (decimated meshes) when it
    has a models_info.json and meshes, else the folder :meth:`BopDataset.models_dir` finds."""
    for cand in (ds.dataset_root / "models_eval", ds.split_root / "models_eval"):
        if (cand / "models_info.json").is_file() and any(cand.glob("obj_*.ply")):
            return cand
    return ds.models_dir()


def scoring_objects(ds, obj_ids: Sequence[int], models: Path | None = None,
                    fallback: dict[int, ObjectData] | None = None) -> tuple[dict[int, ObjectData], str]:
    """Object data for the metrics, as the BOP toolkit takes it: the vertices of ``models`` (when
    given) or of the dataset's evaluation models (:func:`eval_models_dir`), diameters and symmetries
    from their models_info.json. The dataset's models are used only if they hold every object with a
    diameter within 2% of ``fallback``'s (then they are the same objects); otherwise ``fallback``
    (e.g. the checkpoint's surface samples) is returned. Returns (objects, source)."""
    if models is not None:
        return objects_from_bop_models(Path(models), obj_ids), f"BOP models {models}"
    d = eval_models_dir(ds)
    why = "no models folder in the dataset"
    if d is not None:
        try:
            objs = objects_from_bop_models(d, obj_ids)
        except (KeyError, FileNotFoundError, ValueError) as e:
            why = f"{d}: {e}"
        else:
            if fallback is None or all(
                    o in fallback and abs(ob.diameter - fallback[o].diameter) <= 0.02 * fallback[o].diameter
                    for o, ob in objs.items()):
                return objs, f"BOP models {d}"
            why = f"{d}: objects/diameters do not match the checkpoint"
    if fallback is None:
        raise FileNotFoundError(f"no BOP models for the metrics ({why}); pass --models DIR")
    return fallback, f"checkpoint ({why})"


def objects_from_bop_models(models_dir: Path, obj_ids: Sequence[int]) -> dict[int, ObjectData]:
    """ObjectData from a BOP models folder (mesh vertices as the point set, as the BOP toolkit does)."""
    from crt6d.model.data.bop import read_models_info
    from crt6d.model.data.mesh import read_ply

    infos = read_models_info(models_dir)
    out = {}
    for oid in obj_ids:
        if oid not in infos:
            raise KeyError(f"object {oid} not in {models_dir}/models_info.json")
        mesh = read_ply(Path(models_dir) / f"obj_{oid:06d}.ply")
        out[oid] = ObjectData(oid, f"obj_{oid:06d}", infos[oid].diameter, np.asarray(mesh.vertices, np.float64),
                              symmetry_transforms(infos[oid].raw))
    return out


# ----------------------------------------------------------------------------------------- model
def init_from_noisy_gt(requests: Sequence[CropRequest], gts_by_key: dict, images: dict, s: int,
                       noise: tuple[float, float, float], seed: int) -> list[CropRequest]:
    """Give every GT-box request a refine-only start: its GT pose perturbed as in training
    (:func:`crt6d.model.train.perturb.perturb_poses`, sigmas ``noise``), seeded, in request order."""
    import dataclasses

    import torch

    from crt6d.model.inference import crop_box
    from crt6d.model.train.perturb import perturb_poses

    if not requests:
        return list(requests)
    gt = {(g.scene_id, g.im_id, g.gt_id): g for gl in gts_by_key.values() for g in gl}
    R = torch.from_numpy(np.stack([gt[(r.scene_id, r.im_id, r.gt_id)].R for r in requests])).double()
    t = torch.from_numpy(np.stack([gt[(r.scene_id, r.im_id, r.gt_id)].t for r in requests])).double()
    box = torch.from_numpy(np.stack([crop_box(r.bbox) for r in requests])).double()
    K = torch.from_numpy(np.stack([images[(r.scene_id, r.im_id)].K for r in requests])).double()
    Rp, tp = perturb_poses(R, t, box, K, s, torch.Generator().manual_seed(seed), *noise)
    return [dataclasses.replace(r, init_R=Rp[i].numpy(), init_t=tp[i].numpy()) for i, r in enumerate(requests)]


def run_model(core, images: dict, requests: Sequence[CropRequest], n_iter: int | None, batch: int,
              progress: bool, until: str = "all", min_update_deg: float = 0.0,
              min_update_mm: float = 0.0) -> Predictions:
    """Crop, batch and run ``requests`` through the inference core (:class:`crt6d.model.inference.
    InferenceCore`, the code ``crt6d serve`` runs: same crops, tensors, precision and channels_last),
    sorted by image so each image is decoded once. ``images[(scene, im)]`` is a BopImage. Per-image
    time = its crops' crop time + their share (by count) of each batch's model time (after the core's
    untimed warm-up). On CUDA the ``.cpu()`` copy of the outputs synchronises, so the model time is
    the real compute time. ``until`` / ``min_update_deg`` / ``min_update_mm``: anytime refinement as
    served (``all`` or ``converged``; a crop that stopped early repeats its last pose, and confidence, up
    to T)."""
    from crt6d.model.inference import CropInput

    n = core.n_refiners if n_iter is None else int(n_iter)
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    order = sorted(range(len(requests)), key=lambda i: (requests[i].scene_id, requests[i].im_id))
    R_out: list[np.ndarray | None] = [None] * len(requests)
    t_out: list[np.ndarray | None] = [None] * len(requests)
    c_out: list[np.ndarray | None] = [None] * len(requests)
    ran = np.zeros(len(requests), np.int64)
    reasons = [""] * len(requests)
    model_s = 0.0
    image_time: dict[tuple[int, int], float] = defaultdict(float)
    image_size: dict[tuple[int, int], tuple[int, int]] = {}
    bar = tqdm(total=len(requests), desc="eval crops", unit="crop", disable=not progress, file=sys.stderr) if tqdm else None
    cache_key, cache_img = None, None
    if requests:  # untimed, so the first image's time excludes lazy initialisation
        core.warmup((1,))
    for b0 in range(0, len(order), batch):
        idx = order[b0 : b0 + batch]
        crops = []
        for i in idx:
            r = requests[i]
            t0 = time.perf_counter()
            key = (r.scene_id, r.im_id)
            if key != cache_key:
                cache_key, cache_img = key, images[key].load_rgb()
                image_size[key] = (int(cache_img.shape[1]), int(cache_img.shape[0]))
            (crop,), (box,) = core.crop(cache_img, [r.bbox])
            crops.append(CropInput(crop, core.objects.index_of(r.obj_id), box,
                                   np.asarray(images[key].K, np.float64), n, r.init_R, r.init_t,
                                   bbox=np.asarray(r.bbox, np.float64), until=until,
                                   min_update_deg=min_update_deg, min_update_mm=min_update_mm))
            image_time[key] += time.perf_counter() - t0
        t0 = time.perf_counter()
        outs, _ = core.run(crops)
        model_s += time.perf_counter() - t0
        dt = (time.perf_counter() - t0) / len(idx)
        for o, i in zip(outs, idx):
            pad = n + 1 - len(o.R)  # stopped early: its last pose stands for the later iterations
            R_out[i] = np.concatenate([o.R, np.repeat(o.R[-1:], pad, 0)]) if pad else o.R
            t_out[i] = np.concatenate([o.t, np.repeat(o.t[-1:], pad, 0)]) if pad else o.t
            if o.confidence is not None:
                c_out[i] = np.concatenate([o.confidence, np.repeat(o.confidence[-1:], pad)]) if pad else o.confidence
            ran[i], reasons[i] = o.iterations_run, o.stop_reason
            image_time[(requests[i].scene_id, requests[i].im_id)] += dt
        if bar is not None:
            bar.update(len(idx))
    if bar is not None:
        bar.close()
    if not requests:
        return Predictions(np.zeros((0, n + 1, 3, 3)), np.zeros((0, n + 1, 3)), {})
    conf = np.stack(c_out) if all(c is not None for c in c_out) else None
    return Predictions(np.stack(R_out), np.stack(t_out), dict(image_time), image_size, confidence=conf,
                       iterations_run=ran, stop_reason=reasons, model_s=model_s)


# ----------------------------------------------------------------------------------------- scoring
class DepthRenderer:
    """Depth of one object in one pose, for VSD, with the project's moderngl renderer
    (:class:`crt6d.model.data.render.Renderer`; one GL context, one canvas per image size)."""

    def __init__(self, meshes: dict) -> None:
        from crt6d.model.data.render import Renderer  # noqa: F401 - fail early if unavailable

        self.meshes = meshes
        self._renderers: dict[tuple[int, int], object] = {}
        self._uploaded: set[tuple[int, int, str]] = set()

    def __call__(self, obj_id: int, K: np.ndarray, width: int, height: int) -> Callable:
        from crt6d.model.data.render import DrawItem, Lighting, Renderer

        r = self._renderers.get((width, height))
        if r is None:
            r = self._renderers[(width, height)] = Renderer(width, height)
        key = f"obj{obj_id}"
        if (width, height, key) not in self._uploaded:
            r.add_mesh(key, self.meshes[obj_id])
            self._uploaded.add((width, height, key))
        light = Lighting()

        def render(R: np.ndarray, t: np.ndarray) -> np.ndarray:
            P = np.eye(4)
            P[:3, :3], P[:3, 3] = R, t
            return r.render([DrawItem(key, P)], K, light).depth

        return render

    def release(self) -> None:
        for r in self._renderers.values():
            r.release()
        self._renderers.clear()
        self._uploaded.clear()


def vsd_meshes(models: Path | None, ds, objs: dict[int, "ObjectData"]) -> tuple[dict | None, str]:
    """Meshes for the VSD renderer: ``models`` (--models), else the dataset's evaluation models, else
    its models folder, else the built-in procedural set — each only if it has every object with a
    diameter within 2% of the scored objects' (so the rendered model is the evaluated one).
    Returns (meshes | None, source/reason)."""
    from crt6d.model.data.mesh import read_ply

    cands = []
    if models is not None:
        cands.append(("models", Path(models)))
    for d in dict.fromkeys(x for x in (eval_models_dir(ds), ds.models_dir()) if x is not None):
        cands.append(("dataset models", d))
    cands.append(("procedural", None))
    why = []
    for label, folder in cands:
        try:
            if folder is None:
                from crt6d.model.data.procedural import procedural_objects

                meshes, infos = procedural_objects()
            else:
                from crt6d.model.data.bop import read_models_info

                infos = {o: i.raw for o, i in read_models_info(folder).items()}
                meshes = {o: read_ply(Path(folder) / f"obj_{o:06d}.ply") for o in objs if o in infos}
        except Exception as e:  # noqa: BLE001 - try the next source
            why.append(f"{label}: {type(e).__name__}: {e}")
            continue
        ok = all(o in meshes and abs(float(infos[o]["diameter"]) - ob.diameter) <= 0.02 * ob.diameter
                 for o, ob in objs.items())
        if ok:
            return {o: meshes[o] for o in objs}, f"{label}" + (f" {folder}" if folder else "")
        why.append(f"{label}: objects/diameters do not match the checkpoint")
    return None, "no meshes for the depth renderer (" + "; ".join(why) + ")"


@dataclass
class SplitTargets:
    """The targets of a split and their GT: ``targets`` (restricted to images present and to
    ``obj_ids``), ``images`` {(scene, im): BopImage}, ``gts`` (every GT instance of a target object
    in a target image), ``by_key`` {(scene, im, obj): [GtPose]}, ``groups_gt`` (the valid GT per
    key, BOP'19: inst_count most visible), ``valid`` {(scene, im, gt_id): bool}."""

    targets: list[Target]
    source: str
    images: dict
    gts: list[GtPose]
    by_key: dict
    groups_gt: dict
    valid: dict
    skipped_objects: list[int]


def split_targets(ds, obj_ids, targets_path: Path | None = None, max_images: int | None = None,
                  strict: bool = False) -> SplitTargets:
    """Targets from ``targets_path``, else the split's test_targets_bop19.json, else built from the
    GT like BOP does (visib_fract >= 0.1). Targets of objects not in ``obj_ids`` are skipped (listed
    in ``skipped_objects``); with ``strict`` they, and targets naming images the split lacks, raise
    ValueError instead of being dropped (a score must cover every target, as the toolkit's does)."""
    known = set(int(o) for o in obj_ids)
    all_gts = [GtPose(im.scene_id, im.im_id, inst.gt_id, inst.obj_id, inst.R, inst.t, inst.visib_fract)
               for im in ds for inst in im.instances]
    tpath = Path(targets_path) if targets_path is not None else ds.test_targets_path()
    if tpath is not None:
        targets = [Target(t.scene_id, t.im_id, t.obj_id, t.inst_count) for t in ds.test_targets(tpath)]
        source = str(tpath)
    else:
        targets = bop_ar.targets_from_gt(all_gts, 0.1)
        source = "ground truth (visib_fract >= 0.1)"
    have = {im.key for im in ds}
    skipped = sorted({t.obj_id for t in targets if t.obj_id not in known})
    if strict:
        missing = sorted({(t.scene_id, t.im_id) for t in targets if (t.scene_id, t.im_id) not in have})
        if missing:
            raise ValueError(f"{source}: {len(missing)} target images are not in {ds.split_root} "
                             f"(first: scene {missing[0][0]} image {missing[0][1]})")
        if skipped:
            raise ValueError(f"{source}: targets name objects {skipped} that the models do not have")
    targets = [t for t in targets if (t.scene_id, t.im_id) in have and t.obj_id in known]
    image_keys = sorted({(t.scene_id, t.im_id) for t in targets})
    if max_images is not None:
        keep = set(image_keys[:max_images])
        targets = [t for t in targets if (t.scene_id, t.im_id) in keep]
        image_keys = sorted(keep)
    images = {k: ds.image(*k) for k in image_keys}
    tset = {(t.scene_id, t.im_id, t.obj_id): t for t in targets}
    gts = [g for g in all_gts if (g.scene_id, g.im_id, g.obj_id) in tset]
    by_key = defaultdict(list)
    for g in gts:
        by_key[(g.scene_id, g.im_id, g.obj_id)].append(g)
    valid, groups_gt = {}, {}
    for k, gl in by_key.items():
        gl = sorted(gl, key=lambda g: g.gt_id)
        mask = bop_ar.valid_gt_mask(gl, tset[k].inst_count)
        groups_gt[k] = [g for g, m in zip(gl, mask) if m]
        for g, m in zip(gl, mask):
            valid[(g.scene_id, g.im_id, g.gt_id)] = bool(m)
    return SplitTargets(targets, source, images, gts, by_key, groups_gt, valid, skipped)


def bop_errors(requests, preds: Predictions, st: SplitTargets, objs: dict[int, ObjectData], ds,
               vsd: str = "auto", models: Path | None = None, progress: bool = False) -> tuple[dict, dict]:
    """:func:`scoring.bop_pair_errors` of every request, with VSD when ``vsd`` is "auto", every image
    has depth and a depth renderer works here. Returns (errors, the summary's "ar_vsd" block)."""
    has_depth = bool(st.images) and all(im.depth_path is not None for im in st.images.values())
    renderer, reason, source = None, "", None
    if vsd == "off":
        reason = "disabled (--no-vsd)"
    elif not has_depth:
        reason = "the split has no depth images"
    else:
        meshes, msg = vsd_meshes(models, ds, objs)
        if meshes is None:
            reason = msg
        else:
            try:
                renderer = DepthRenderer(meshes)
                source = msg
            except Exception as e:  # noqa: BLE001 - no GL here: report, do not fail the evaluation
                reason = f"depth renderer unavailable ({type(e).__name__}: {e})"
    try:
        errors = bop_pair_errors(requests, preds, st.by_key, objs, st.images, renderer, progress=progress)
    except Exception as e:  # noqa: BLE001 - e.g. a GL failure at the first render: retry without VSD
        if renderer is None:
            raise
        reason = f"depth rendering failed ({type(e).__name__}: {e})"
        renderer.release()
        renderer = None
        errors = bop_pair_errors(requests, preds, st.by_key, objs, st.images, None, progress=progress)
    finally:
        if renderer is not None:
            renderer.release()
    info = {"available": renderer is not None, "reason": reason or None, "meshes": source,
            "delta_mm": bop_ar.VSD_DELTA, "taus": list(bop_ar.VSD_TAUS)}
    return errors, info


def hold_from_truth(core, images: dict, requests: Sequence[CropRequest], groups_gt: dict, objs: dict,
                    n_iter: int | None, batch: int, progress: bool) -> dict:
    """"A right start stays right": refine every GT-box crop from its exact ground-truth pose
    (iteration 0 = the truth, so 100 % by construction) and count, per iteration, the targets still
    within 0.1 d (and 0.05 d) ADD(-S), with the median drift from the truth: rotation (deg, over the
    objects without symmetries, whose plain rotation error is meaningful) and relative depth
    (|t_z / t_z,gt - 1|, %, all objects). A refiner that contracts toward the
    truth keeps these at 100 % and 0; one whose updates are noise walks away step by step."""
    reqs = init_from_noisy_gt(requests, groups_gt, images, core.input_size, (0.0, 0.0, 0.0), 0)
    preds = run_model(core, images, reqs, n_iter, batch, progress)
    n_it = preds.R.shape[1] if len(reqs) else (n_iter or 0) + 1
    gt = {(g.scene_id, g.im_id, g.gt_id): g for gl in groups_gt.values() for g in gl}
    per_iter = {}
    for it in range(n_it):
        rot, dep = [], []
        for i, r in enumerate(reqs):
            g = gt[(r.scene_id, r.im_id, r.gt_id)]
            if not objs[r.obj_id].symmetric:
                rot.append(metrics.re(preds.R[i, it], g.R))
            dep.append(abs(float(preds.t[i, it][2]) / float(g.t[2]) - 1.0) * 100.0)
        o = add_type_metrics(pair_requests(reqs, preds.R[:, it], preds.t[:, it], groups_gt, objs), objs)["overall"]
        per_iter[str(it)] = {"add_s_0.1d": o.get("add_s_0.1d"), "add_s_0.05d": o.get("add_s_0.05d"),
                             "n": o.get("n", 0),
                             "median_rotation_drift_deg": round(float(np.median(rot)), 3) if rot else None,
                             "median_depth_drift_pct": round(float(np.median(dep)), 3) if dep else None}
    return {"start": "ground truth (exact), GT boxes; iteration 0 is the start", "iterations": per_iter}


CONFIDENCE_HIT_FACTOR = 0.1  # what the confidence estimates: ADD(-S) < 0.1 d


def confidence_summary(conf: np.ndarray | None, hits: np.ndarray, cfg: EvalConfig, core) -> dict:
    """The summary's ``confidence`` block: per iteration AUROC, ECE (10 bins), the most confident quarter's
    hit rate (:mod:`.confidence`), the reliability plot's path and the per-estimate confidences and hits
    (for pooling splits: ``python -m crt6d.model.eval.confidence``)."""
    from . import confidence as C

    if conf is None:
        why = "the checkpoint has no verification head" if not core.has_confidence else "no estimates"
        return {"available": False, "reason": why}
    per_iter = C.report(conf, hits)
    png = cfg.reliability_png
    if png is None and (cfg.summary_path or cfg.out) is not None:
        base = Path(cfg.summary_path or cfg.out)
        png = base.with_name(base.stem + "_reliability.png")
    if png is not None:
        C.reliability_png(png, per_iter, f"{cfg.checkpoint.name} on {cfg.split or cfg.data.name}: confidence vs "
                                         "ADD(-S)@0.1d hits")
    return {"available": True, "hit": f"ADD(-S) < {CONFIDENCE_HIT_FACTOR:g} d (unpaired estimates are misses)",
            "iterations": per_iter, "reliability_png": None if png is None else str(png),
            "per_estimate": {"confidence": np.round(conf, 5).tolist(), "hit": hits.astype(int).tolist()}}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="crt6d eval", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, type=Path, help="crt6d checkpoint (.safetensors)")
    p.add_argument("--data", required=True, type=Path, help="BOP dataset root (or a split folder)")
    p.add_argument("--split", default=None, help="split folder under --data (e.g. test, real-dev); omit if --data is the split")
    p.add_argument("--boxes", default="gt", help="'gt' (bbox_visib of each valid target) or a BOP detections JSON")
    p.add_argument("--box-jitter", type=float, default=0.0, help="with --boxes gt: jitter centre/size by U(-F,F) (default 0)")
    p.add_argument("--seed", type=int, default=0, help="seed of the box jitter")
    p.add_argument("--iterations", type=int, default=None, help="refinement iterations (default: all refiners)")
    p.add_argument("--init-gt-noise", type=float, nargs=3, default=None, metavar=("DEG", "XY", "Z"),
                   help="refine-only evaluation: start every crop from its GT pose perturbed by these sigmas "
                        "(rotation deg per axis, centre in crop sides, log depth), seeded by --seed; "
                        "iteration 0 is then the noisy start, e.g. 15 0.05 0.1")
    p.add_argument("--no-hold", action="store_true",
                   help="skip the second pass from the true pose (with --boxes gt the summary's hold_from_truth: "
                        "the targets still within 0.1 d after each iteration when started right)")
    p.add_argument("--until", default="all", choices=("all", "converged"),
                   help="anytime refinement as served: every step (all) or until the last update is below "
                        "--min-update-deg and --min-update-mm (converged); a crop that stopped keeps its pose "
                        "for the later iterations")
    p.add_argument("--min-update-deg", type=float, default=6.0, help="with --until converged (default 6, as served)")
    p.add_argument("--min-update-mm", type=float, default=12.0, help="with --until converged (default 12, as served)")
    p.add_argument("--reliability-png", type=Path, default=None,
                   help="the confidence's reliability plot (default: beside --summary, else --out: "
                        "STEM_reliability.png; none without either)")
    p.add_argument("--batch", type=int, default=16, help="crops per forward pass")
    p.add_argument("--device", default="cpu", help="torch device (auto, cpu, cuda, cuda:0)")
    p.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16", "fp16"),
                   help="as crt6d serve --precision: auto = bf16 on CPUs with AMX, bf16/fp16 on CUDA, else fp32")
    p.add_argument("--out", type=Path, default=None,
                   help="BOP results CSV of the final iteration; name METHOD_DATASET-SPLIT.csv (warns otherwise)")
    p.add_argument("--csv-per-iteration", action="store_true", help="also write one results CSV per iteration")
    p.add_argument("--models", type=Path, default=None,
                   help="BOP models folder for the metrics (default: the dataset's models_eval when it has the "
                        "checkpoint's objects, else the checkpoint's points)")
    p.add_argument("--max-images", type=int, default=None, help="evaluate only the first N target images")
    p.add_argument("--no-vsd", action="store_true", help="skip AR_VSD even when depth exists")
    p.add_argument("--json", action="store_true", help="print the JSON summary to stdout (else a table)")
    p.add_argument("--summary", type=Path, default=None, help="also write the JSON summary to this file")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (CPU)")
    return p


def _iteration_csv_path(out: Path, it: int) -> Path:
    """``M_D-S.csv`` -> ``Mit{it}_D-S.csv`` (still a valid BOP name); any other name -> ``stem.iter{it}.csv``."""
    try:
        r = results.parse_result_filename(out)
        name = results.result_filename(f"{r.method}it{it}", r.dataset, r.split, r.split_type)
    except ValueError:
        name = f"{out.stem}.iter{it}{out.suffix or '.csv'}"
    return out.with_name(name)


def evaluate(cfg: EvalConfig, log=print) -> dict:
    """Run the whole evaluation; returns the JSON summary (see module docstring)."""
    import torch

    from crt6d.model.data.bop import BopDataset
    from crt6d.model.inference import BOX_SCALE, InferenceCore

    ds = BopDataset(cfg.data, cfg.split)
    core, loaded = InferenceCore.from_checkpoint(cfg.checkpoint, device=cfg.device, precision=cfg.precision)
    objects = loaded.objects
    known = set(int(o) for o in objects.obj_ids)

    # targets (the BOP file when present, restricted to images we have, else from the GT) and the
    # valid GT per target (BOP'19: inst_count most visible); by_key holds all GT of target objects
    st = split_targets(ds, known, None, cfg.max_images)
    targets, images, gts, by_key, groups_gt, valid = st.targets, st.images, st.gts, st.by_key, st.groups_gt, st.valid
    image_keys = sorted(images)

    # boxes
    if cfg.boxes == "gt":
        bboxes = {(im.scene_id, im.im_id, inst.gt_id): inst.bbox_visib for im in images.values() for inst in im.instances}
        requests = gt_requests(gts, valid, bboxes, cfg.box_jitter, cfg.seed)
        boxes_info = {"source": "gt", "field": "bbox_visib", "jitter": cfg.box_jitter, "seed": cfg.seed,
                      "scale": BOX_SCALE}
        if cfg.init_gt_noise is not None:
            requests = init_from_noisy_gt(requests, groups_gt, images, core.input_size, cfg.init_gt_noise, cfg.seed)
            boxes_info["init"] = {"source": "ground truth + noise (iteration 0 = the noisy start, refine-only)",
                                  "sigma_rot_deg": cfg.init_gt_noise[0], "sigma_xy_crop": cfg.init_gt_noise[1],
                                  "sigma_log_depth": cfg.init_gt_noise[2], "seed": cfg.seed}
    else:
        dets = load_detections(Path(cfg.boxes))
        requests = detection_requests(dets, targets)
        boxes_info = {"source": "detections", "file": str(cfg.boxes), "n_detections_in_file": len(dets),
                      "selection": "per target, the inst_count best-scored detections", "scale": BOX_SCALE}

    # objects for the metrics: the models the BOP toolkit reads (--models, else the dataset's
    # models_eval) when they are the checkpoint's objects, else the checkpoint's own points
    objs, objects_source = scoring_objects(ds, sorted(known), cfg.models, objects_from_checkpoint(objects))

    # network
    log(f"eval: {len(images)} images, {len(targets)} targets, {len(requests)} crops, device {cfg.device}")
    anytime = {} if cfg.until == "all" else {"until": cfg.until, "min_update_deg": cfg.min_update_deg,
                                              "min_update_mm": cfg.min_update_mm}
    preds = run_model(core, images, requests, cfg.iterations, cfg.batch, cfg.progress, **anytime)
    n_iters = preds.R.shape[1] if len(requests) else (cfg.iterations or 0) + 1
    hits = np.zeros((len(requests), n_iters))  # per estimate and iteration: within 0.1 d of its GT
    image_time = {k: preds.image_time.get(k, 0.0) for k in image_keys}

    # BOP errors of every (request, GT) pair for all iterations; VSD only with depth + a renderer
    pair_err, vsd_info = bop_errors(requests, preds, st, objs, ds, cfg.vsd, cfg.models, cfg.progress)

    per_iter = {}
    csv_paths = {}
    for it in range(n_iters):
        ests, ests_gt = [], defaultdict(list)
        for i, r in enumerate(requests):
            # the results CSV's score: the pose's confidence when the checkpoint has a verification head
            score = float(preds.confidence[i, it]) if preds.confidence is not None else r.score
            e = IndexedEstimate(i, scene_id=r.scene_id, im_id=r.im_id, obj_id=r.obj_id, score=score,
                                 R=preds.R[i, it], t=preds.t[i, it],
                                 time=round(image_time.get((r.scene_id, r.im_id), 0.0), 6))
            ests.append(e)
            ests_gt[(r.scene_id, r.im_id, r.obj_id)].append((e, r.gt_id))
        pairs = pair_estimates(ests_gt, groups_gt, objs)
        for g, e, err in pairs:
            if e is not None:
                hits[e.req, it] = float(err < CONFIDENCE_HIT_FACTOR * objs[g.obj_id].diameter)
        add_m = add_type_metrics(pairs, objs)
        bop_m = bop_metrics(ests, gts, targets, objs,
                            lambda e, g, _it=it: {n: v[_it] for n, v in pair_err[(e.req, g.gt_id)].items()})
        per_object = {}
        for o in sorted(set(add_m["per_object"]) | set(bop_m["per_object"])):
            per_object[str(o)] = {"name": objs[o].name, **add_m["per_object"].get(o, {}), **bop_m["per_object"].get(o, {})}
        per_iter[str(it)] = {"overall": {**add_m["overall"], **bop_m["overall"]},
                             "mean_over_objects": add_m["mean_over_objects"], "per_object": per_object,
                             "bop_recall_per_threshold": bop_m["per_threshold"],
                             "ceilings": error_ceilings(pairs, objs)}
        final = it == n_iters - 1
        if cfg.out is not None and cfg.csv_per_iteration:
            path = _iteration_csv_path(cfg.out, it)
            results.write_results(path, ests, validate_name=False)
            csv_paths[str(it)] = str(path)
        if cfg.out is not None and final:
            results.write_results(cfg.out, ests, validate_name=False)
            csv_paths["final"] = str(cfg.out)

    hold = None
    if cfg.hold and cfg.boxes == "gt" and cfg.init_gt_noise is None and requests:
        log("eval: second pass from the true pose (hold_from_truth; --no-hold skips it)")
        hold = hold_from_truth(core, images, requests, groups_gt, objs, cfg.iterations, cfg.batch, cfg.progress)

    conf_block = confidence_summary(preds.confidence, hits, cfg, core)
    times = [v for v in image_time.values()]
    summary = {
        "checkpoint": str(cfg.checkpoint),
        "data": str(ds.split_root),
        "split": cfg.split,
        "device": str(core.device),
        "precision": core.precision,
        "boxes": boxes_info,
        "targets": {"source": st.source, "n_targets": len(targets),
                    "n_valid_gt": sum(len(v) for v in groups_gt.values()),
                    "skipped_objects_not_in_checkpoint": st.skipped_objects},
        "n_images": len(images),
        "n_estimates": len(requests),
        "objects_source": objects_source,
        "iterations": per_iter,
        "final_iteration": n_iters - 1,
        "ar_vsd": vsd_info,
        "hold_from_truth": hold,
        "confidence": conf_block,
        "refinement": {"until": cfg.until,
                       **({"min_update_deg": cfg.min_update_deg, "min_update_mm": cfg.min_update_mm}
                          if cfg.until == "converged" else {}),
                       "mean_iterations_run": round(float(np.mean(preds.iterations_run)), 4)
                       if preds.iterations_run is not None and len(requests) else None,
                       "stop_reasons": {k: preds.stop_reason.count(k) for k in sorted(set(preds.stop_reason or []))},
                       "model_crops_per_s": round(len(requests) / preds.model_s, 2) if preds.model_s > 0 else None},
        "results_csv": csv_paths,
        "time_per_image_s": {"mean": round(float(np.mean(times)), 6) if times else None,
                             "note": "crop + network share per image; no detector, no image decoding"},
        "units": "percent (ADD(-S)@k d, AUC ADD(-S) to 10 cm, n deg n cm, BOP'19 AR); n = valid GT targets",
        "torch_threads": torch.get_num_threads(),
    }
    if cfg.out is not None:
        try:
            results.parse_result_filename(cfg.out)
        except ValueError as e:
            summary["results_csv_name_warning"] = str(e)
    return summary


def format_table(summary: dict) -> str:
    cols = ["add_s_0.02d", "add_s_0.05d", "add_s_0.1d", "auc_add_s_10cm", "2deg2cm", "5deg5cm",
            "ar_mssd", "ar_mspd", "ar_vsd", "ar"]
    b = summary["boxes"]
    lines = [f"boxes: {b['source']}" + (f" (jitter {b['jitter']})" if b["source"] == "gt" else f" ({b['file']})"),
             f"images {summary['n_images']}  valid GT {summary['targets']['n_valid_gt']}  estimates {summary['n_estimates']}",
             "iter  " + "  ".join(f"{c:>14}" for c in cols)]
    for it, d in summary["iterations"].items():
        o = d["overall"]
        lines.append(f"{it:>4}  " + "  ".join(f"{o[c]:>14.2f}" if c in o else f"{'-':>14}" for c in cols))
    if not summary["ar_vsd"]["available"]:
        lines.append(f"AR_VSD unavailable: {summary['ar_vsd']['reason']}")
    cis = [(it, d["overall"]["add_s_0.1d_ci95"]) for it, d in summary["iterations"].items()
           if "add_s_0.1d_ci95" in d["overall"]]
    if cis:
        n = next(iter(summary["iterations"].values()))["overall"]["n"]
        lines.append(f"add_s_0.1d 95 % interval (Wilson, n = {n}): "
                     + "  ".join(f"{it}: {lo:.1f}-{hi:.1f}" for it, (lo, hi) in cis))
    conf = summary.get("confidence") or {}
    if conf.get("available"):
        from .confidence import format_report

        lines.append("confidence (hit: ADD(-S) < 0.1 d), per iteration:")
        lines.append(format_report(conf["iterations"]))
        if conf.get("reliability_png"):
            lines.append(f"reliability plot: {conf['reliability_png']}")
    elif conf:
        lines.append(f"confidence unavailable: {conf.get('reason')}")
    ref = summary.get("refinement") or {}
    if ref.get("until", "all") != "all":
        lines.append(f"refinement until {ref['until']} (min update {ref.get('min_update_deg')} deg, "
                     f"{ref.get('min_update_mm')} mm): mean steps {ref.get('mean_iterations_run')}, "
                     f"stops {ref.get('stop_reasons')}")
    if ref.get("model_crops_per_s"):
        lines.append(f"network crops/s (this process, batches of the eval): {ref['model_crops_per_s']}")
    hold = summary.get("hold_from_truth")
    if hold:
        its = hold["iterations"]
        lines.append("started from the true pose (hold_from_truth), per iteration: ADD(-S)@0.1d "
                     + " / ".join(f"{d['add_s_0.1d']:.1f}" for d in its.values())
                     + "; median drift rotation "
                     + " / ".join("-" if d["median_rotation_drift_deg"] is None else f"{d['median_rotation_drift_deg']:.2f}"
                                  for d in its.values())
                     + " deg, depth " + " / ".join(f"{d['median_depth_drift_pct']:.2f}" for d in its.values()) + " %")
    ceil_cols = [*CEILING_KEYS, "median_depth_error"]
    first = next(iter(summary["iterations"].values()), {}).get("ceilings")
    if first:
        lines += [f"ADD(-S)@{first['factor']:g}d with one part of the pose true (what fails the targets; "
                  f"depth_within: |t_z error| < {first['factor']:g}d alone; median_depth_error: |t_z/t_z,gt - 1|, %):",
                  "iter  " + "  ".join(f"{c:>18}" for c in ceil_cols)]
        for it, d in summary["iterations"].items():
            c = d["ceilings"]
            lines.append(f"{it:>4}  " + "  ".join(f"{c[k]:>18.2f}" if c.get(k) is not None else f"{'-':>18}"
                                              for k in ceil_cols))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    if args.boxes != "gt" and not Path(args.boxes).is_file():
        print(f"crt6d eval: --boxes must be 'gt' or an existing detections JSON, got {args.boxes!r}", file=sys.stderr)
        return 2
    if args.boxes != "gt" and args.init_gt_noise:
        print("crt6d eval: --init-gt-noise applies to --boxes gt only", file=sys.stderr)
        return 2
    if args.init_gt_noise and min(args.init_gt_noise) < 0:
        print("crt6d eval: --init-gt-noise values must be >= 0", file=sys.stderr)
        return 2
    if args.boxes != "gt" and args.box_jitter:
        print("crt6d eval: --box-jitter applies to --boxes gt only", file=sys.stderr)
        return 2
    cfg = EvalConfig(checkpoint=args.checkpoint, data=args.data, split=args.split, boxes=args.boxes,
                     box_jitter=args.box_jitter, seed=args.seed, iterations=args.iterations, batch=args.batch,
                     device=args.device, precision=args.precision, out=args.out, csv_per_iteration=args.csv_per_iteration,
                     models=args.models, max_images=args.max_images,
                     progress=not args.no_progress, vsd="off" if args.no_vsd else "auto",
                     init_gt_noise=tuple(args.init_gt_noise) if args.init_gt_noise else None,
                     hold=not args.no_hold, until=args.until, min_update_deg=args.min_update_deg,
                     min_update_mm=args.min_update_mm, reliability_png=args.reliability_png,
                     summary_path=args.summary)
    if cfg.out is not None:
        try:
            results.parse_result_filename(cfg.out)
        except ValueError as e:
            print(f"crt6d eval: warning: {e}", file=sys.stderr)
    log = (lambda *a: print(*a, file=sys.stderr))
    try:
        summary = evaluate(cfg, log=log)
    except (FileNotFoundError, KeyError, ValueError) as e:
        print(f"crt6d eval: error: {e}", file=sys.stderr)
        return 1
    text = json.dumps(summary, indent=2)
    if args.summary is not None:
        args.summary.parent.mkdir(parents=True, exist_ok=True)
        args.summary.write_text(text + "\n")
    print(text if args.json else format_table(summary))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
