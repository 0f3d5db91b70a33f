"""``crt6d score``: the BOP'19 scores of a results file, ours or another method's.

    crt6d score --data /work/shared/lmo --split real-dev --results METHOD_lmo-realdev.csv \\
        [--targets test_targets_bop19.json] [--models DIR] [--no-vsd] [--out SUMMARY.json] [--json]
        [--against OTHER_lmo-realdev.csv]

The numbers are the BOP toolkit's (``scripts/eval_bop19_pose.py``): per target only the
``inst_count`` best-scored estimates of that object in that image count; errors on the vertices of
the dataset's evaluation models (``models_eval/``, else ``models/``; ``--models`` overrides); MSSD
thresholds 0.05..0.5 x diameter, MSPD 5..50 px at a 640-pixel-wide image, VSD (only where the split
has depth and a depth renderer works) delta 15 mm and tau, threshold 0.05..0.5; greedy matching in
decreasing score with strict ``<``; recall pooled over all valid GT. The scoring is the code that
``crt6d eval`` runs on its own estimates (:func:`scoring.bop_pair_errors`, :func:`scoring.bop_scores`).

Targets: ``--targets``, else the split's (or dataset's) ``test_targets_bop19.json``, else built from
the GT (visib_fract >= 0.1). Every target image must be in the split. The summary (``--out``) holds
AR, AR_VSD, AR_MSSD, AR_MSPD, the recall at every threshold, per object, the ADD(-S) recall at
0.02 / 0.05 / 0.1 x diameter with the 95 % Wilson interval of each, and every scored estimate's
errors, all as fractions in [0, 1] like the toolkit prints them.

``--against OTHER.csv`` scores a second results file on the same targets and compares the two on
ADD(-S)@0.1d target by target: how many targets each gets that the other misses, and the exact McNemar
p-value of that split (on a few dozen targets, differences of two or three targets are common between
equally good methods; :mod:`significance`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from . import bop_ar, results, run, scoring, significance

__all__ = ["score_results", "format_table", "main"]


def _image_size(ds, im) -> tuple[int, int]:
    """(width, height): the dataset's camera.json (the toolkit's im_size), else the image itself."""
    cam = ds.dataset_root / "camera.json"
    if cam.is_file():
        c = json.loads(cam.read_text())
        if "width" in c and "height" in c:
            return int(c["width"]), int(c["height"])
    if im.rgb_path is not None:
        import cv2

        a = cv2.imread(str(im.rgb_path), cv2.IMREAD_UNCHANGED)
        if a is not None:
            return int(a.shape[1]), int(a.shape[0])
    raise FileNotFoundError(f"image size of scene {im.scene_id} image {im.im_id}: no camera.json in "
                            f"{ds.dataset_root} and no readable image")


def _num(x: float) -> float | None:
    """JSON value of an error/recall: inf (the toolkit's far-apart shortcut) -> null."""
    return None if not math.isfinite(x) else round(float(x), 6)


def score_results(data: str | Path, split: str | None, results_path: str | Path,
                  targets_path: str | Path | None = None, models: str | Path | None = None,
                  vsd: str = "auto", progress: bool = False, against: str | Path | None = None) -> dict:
    """Score a BOP'19 results CSV on a BOP split; returns the JSON summary (see module docstring).
    ``against``: a second results CSV, scored the same way and compared target by target
    (``"comparison"``). Raises ValueError (malformed CSV, targets outside the split or the models) or
    FileNotFoundError."""
    out, (hits_a, valid) = _score_one(data, split, results_path, targets_path, models, vsd, progress)
    if against is not None:
        other, (hits_b, _) = _score_one(data, split, against, targets_path, models, "off", progress)
        cmp = {"results_a": str(results_path), "results_b": str(against), "metric": "ADD(-S)@0.1d",
               **significance.paired_comparison(hits_a, hits_b, valid)}
        cmp["ar_mssd_b"], cmp["ar_mspd_b"] = other["ar_mssd"], other["ar_mspd"]
        out["comparison"] = cmp
    return out


def _score_one(data, split, results_path, targets_path, models, vsd, progress) -> tuple[dict, tuple[set, set]]:
    """One file's summary, and the keys of the valid GT it gets within 0.1 d and of all valid GT."""
    from crt6d.model.data.bop import BopDataset, read_models_info

    rows = results.read_results(results_path, check_times=True)  # a malformed file fails first
    ds = BopDataset(data, split)
    mdir = Path(models) if models is not None else run.eval_models_dir(ds)
    if mdir is None:
        raise FileNotFoundError(f"no models_eval/ or models/ with models_info.json for {ds.split_root}; pass --models DIR")
    st = run.split_targets(ds, read_models_info(mdir).keys(), targets_path, strict=True)
    objs = run.objects_from_bop_models(mdir, sorted({t.obj_id for t in st.targets}))

    # per target its inst_count best-scored estimates: the only ones the toolkit evaluates
    top = bop_ar.select_top(rows, st.targets)
    kept = [e for t in st.targets for e in top[(t.scene_id, t.im_id, t.obj_id)]]
    requests = [run.CropRequest(e.scene_id, e.im_id, e.obj_id, (0.0, 0.0, 0.0, 0.0), e.score) for e in kept]
    preds = run.Predictions(
        np.stack([e.R for e in kept])[:, None] if kept else np.zeros((0, 1, 3, 3)),
        np.stack([e.t for e in kept])[:, None] if kept else np.zeros((0, 1, 3)),
        {}, {k: _image_size(ds, im) for k, im in st.images.items()})
    pair_err, vsd_info = run.bop_errors(requests, preds, st, objs, ds, vsd,
                                        Path(models) if models is not None else None, progress)
    ests = [scoring.IndexedEstimate(i, scene_id=e.scene_id, im_id=e.im_id, obj_id=e.obj_id, score=e.score,
                                    R=e.R, t=e.t, time=e.time) for i, e in enumerate(kept)]
    sc = scoring.bop_scores(ests, st.gts, st.targets, objs,
                            lambda e, g: {n: v[0] for n, v in pair_err[(e.req, g.gt_id)].items()}, hit_keys=True)
    ci = {k: [round(x, 6) for x in significance.wilson_interval(len(h), sc["n_valid_gt"])]
          for k, h in sc.get("add_s_hit_keys", {}).items()}

    errors = []
    for i, e in enumerate(kept):
        for g in sorted(st.by_key.get((e.scene_id, e.im_id, e.obj_id), []), key=lambda g: g.gt_id):
            d = pair_err[(i, g.gt_id)]
            row = {"scene_id": e.scene_id, "im_id": e.im_id, "obj_id": e.obj_id, "score": e.score,
                   "gt_id": g.gt_id, "gt_valid": bool(st.valid.get((g.scene_id, g.im_id, g.gt_id))),
                   **{n: _num(float(d[n][0])) for n in ("mssd", "mspd", "ad")}}
            if "vsd" in d:
                row["vsd"] = [_num(float(v)) for v in d["vsd"][0]]
            errors.append(row)

    def fr(d):
        return {k: (fr(v) if isinstance(v, dict) else _num(v)) for k, v in d.items()}

    summary = {
        "results": str(results_path),
        "data": str(ds.split_root),
        "split": split,
        "models": str(mdir),
        "targets": {"source": st.source, "n_targets": len(st.targets), "n_valid_gt": sc["n_valid_gt"]},
        "estimates": {"rows": len(rows), "scored": len(kept), "ignored": len(rows) - len(kept),
                      "note": "scored = per target its inst_count best-scored estimates; the rest "
                              "(other images/objects, lower scores) are not evaluated, as in the BOP toolkit"},
        "ar": _num(sc["ar"]) if "ar" in sc else None,
        "ar_vsd": _num(sc["ar_vsd"]) if "ar_vsd" in sc else None,
        "ar_mssd": _num(sc["ar_mssd"]),
        "ar_mspd": _num(sc["ar_mspd"]),
        "recall_mssd": fr(sc["recall_mssd"]),
        "recall_mspd": fr(sc["recall_mspd"]),
        **({"recall_vsd": fr(sc["recall_vsd"])} if "recall_vsd" in sc else {}),
        "recall_add_s": fr(sc["recall_add_s"]),
        "recall_add_s_ci95": ci,
        "per_object": {str(o): {"name": objs[o].name, **fr(v)} for o, v in sc["per_object"].items()},
        "vsd": vsd_info,
        "units": "fractions in [0, 1] (as the BOP toolkit prints them); MSSD thresholds x diameter, MSPD "
                 "thresholds px at a 640-wide image, ADD(-S) thresholds x diameter; errors: mssd, ad in mm, "
                 "mspd in px x 640/width, null = inf (centres at least one diameter apart: the toolkit's shortcut)",
        "errors": errors,
    }
    return summary, (sc.get("add_s_hit_keys", {}).get("0.1", set()), sc.get("valid_gt_keys", set()))


def format_table(s: dict) -> str:
    def v(x):
        return f"{x:.4f}" if x is not None else "-"

    lines = [f"results: {s['results']}  ({s['estimates']['rows']} rows, {s['estimates']['scored']} scored)",
             f"targets: {s['targets']['source']}  ({s['targets']['n_targets']} targets, "
             f"{s['targets']['n_valid_gt']} valid GT)",
             f"models:  {s['models']}",
             "",
             f"AR       {v(s['ar'])}",
             f"AR_VSD   {v(s['ar_vsd'])}" + ("" if s["vsd"]["available"] else f"  ({s['vsd']['reason']})"),
             f"AR_MSSD  {v(s['ar_mssd'])}",
             f"AR_MSPD  {v(s['ar_mspd'])}",
             "",
             "recall per threshold"]
    for name, unit in (("mssd", "x diameter"), ("mspd", "px @ 640 wide")):
        d = s[f"recall_{name}"]
        lines.append(f"  {name.upper()} ({unit})")
        lines.append("    th      " + " ".join(f"{k:>6}" for k in d))
        lines.append("    recall  " + " ".join(f"{v(x):>6}" for x in d.values()))
    if "recall_vsd" in s:
        lines.append("  VSD (mean over thresholds, per tau)")
        lines.append("    " + "  ".join(f"{tau}: {v(float(np.mean(list(d.values()))))}"
                                        for tau, d in s["recall_vsd"].items()))
    lines.append("  ADD(-S) (x diameter)  " + "  ".join(f"{k}d: {v(x)}" for k, x in s["recall_add_s"].items()))
    if "0.1" in s.get("recall_add_s_ci95", {}):
        lo, hi = s["recall_add_s_ci95"]["0.1"]
        lines.append(f"  ADD(-S)@0.1d 95 % interval (Wilson, {s['targets']['n_valid_gt']} valid GT): {lo:.4f} .. {hi:.4f}")
    lines += ["", "per object"]
    cols = ["ar_mssd", "ar_mspd"] + (["ar_vsd", "ar"] if s["ar_vsd"] is not None else []) + ["recall_add_s_0.1d"]
    lines.append(f"  {'obj':>4}  {'name':<14}" + "".join(f"{c:>18}" for c in cols))
    for o, d in s["per_object"].items():
        lines.append(f"  {o:>4}  {d['name']:<14}" + "".join(f"{v(d.get(c)):>18}" for c in cols))
    if "comparison" in s:
        c = s["comparison"]
        lines += ["", f"against {c['results_b']} on {c['metric']}, {c['n']} valid GT",
                  f"  A (this file) {c['a']} = {c['recall_a']:.4f} [{c['ci95_a'][0]:.4f} .. {c['ci95_a'][1]:.4f}]   "
                  f"B {c['b']} = {c['recall_b']:.4f} [{c['ci95_b'][0]:.4f} .. {c['ci95_b'][1]:.4f}]",
                  f"  both {c['both']}  only A {c['only_a']}  only B {c['only_b']}  neither {c['neither']}   "
                  f"exact McNemar p = {c['p_value']:.3g}",
                  f"  AR_MSSD A {v(s['ar_mssd'])} B {v(c['ar_mssd_b'])}   AR_MSPD A {v(s['ar_mspd'])} B {v(c['ar_mspd_b'])}"]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="crt6d score", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("--data", required=True, type=Path, help="BOP dataset root (or a split folder)")
    p.add_argument("--split", default=None, help="split folder under --data (e.g. test, real-dev); omit if --data is the split")
    p.add_argument("--results", required=True, type=Path, help="BOP'19 results CSV (scene_id,im_id,obj_id,score,R,t,time)")
    p.add_argument("--targets", type=Path, default=None, help="test_targets_bop19.json (default: the split's or dataset's)")
    p.add_argument("--models", type=Path, default=None,
                   help="BOP models folder to score with (default: the dataset's models_eval)")
    p.add_argument("--no-vsd", action="store_true", help="skip AR_VSD even when the split has depth")
    p.add_argument("--out", type=Path, default=None, help="write the JSON summary to this file")
    p.add_argument("--json", action="store_true", help="print the JSON summary to stdout (else a table)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--against", type=Path, default=None,
                   help="a second results CSV on the same split: compare the two target by target on "
                        "ADD(-S)@0.1d (counts each way, exact McNemar p-value)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        summary = score_results(args.data, args.split, args.results, args.targets, args.models,
                                "off" if args.no_vsd else "auto", progress=not args.no_progress,
                                against=args.against)
    except (FileNotFoundError, KeyError, ValueError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"crt6d score: error: {msg}", file=sys.stderr)
        return 1
    text = json.dumps(summary, indent=2)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text if args.json else format_table(summary))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
