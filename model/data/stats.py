"""``crt6d synth-stats``: appearance statistics of the object crops of a BOP set (renders vs photos).

    crt6d synth-stats --data /work/shared/lmo --split real-dev --compare /tmp/look/a --exclude-objects 10 11

For every visible GT instance (``visib_fract >= --min-visib``, default 0.1) the crop that the network
sees at test time is taken: the square box around ``bbox_visib`` enlarged 1.2x, resampled to 128 px
(:func:`crt6d.model.crop.crop_image`). Per crop:

* ``brightness``: mean V of HSV (0-255), ``saturation``: mean S (0-255),
* ``contrast``: standard deviation of the grey image, ``sharpness``: variance of its Laplacian (3x3),
* ``dark``: 1 when the mean grey is below 60 (the set's mean is the dark fraction).

Each statistic is reported as median and interquartile range (the dark fraction as a share). With a
second set (``--compare``) both are printed side by side, each row marked ``in`` when set 1's median
lies inside set 2's IQR, and the two sets' pooled hue-saturation histograms (30 x 16 bins, pixels with
V < 20 left out) are compared by the Bhattacharyya distance (0 = same colours, 1 = disjoint). Pure
numpy / OpenCV.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

import cv2
import numpy as np

__all__ = ["STATS", "crop_stats", "collect", "summarise", "compare", "hist_distance", "main"]

STATS = ("brightness", "saturation", "contrast", "sharpness", "dark")
CROP = 128
DARK_GREY = 60.0
_HIST_BINS = (30, 16)


def crop_stats(crop_rgb: np.ndarray) -> dict[str, float]:
    """Statistics of one RGB uint8 crop (see the module docstring)."""
    hsv = cv2.cvtColor(crop_rgb, cv2.COLOR_RGB2HSV)
    grey = cv2.cvtColor(crop_rgb, cv2.COLOR_RGB2GRAY)
    lap = cv2.Laplacian(grey, cv2.CV_64F, ksize=1)
    return {"brightness": float(hsv[..., 2].mean()), "saturation": float(hsv[..., 1].mean()),
            "contrast": float(grey.std()), "sharpness": float(lap.var()),
            "dark": float(grey.mean() < DARK_GREY)}


def _hs_hist(crop_rgb: np.ndarray) -> np.ndarray:
    hsv = cv2.cvtColor(crop_rgb, cv2.COLOR_RGB2HSV)
    valid = (hsv[..., 2] >= 20).astype(np.uint8)
    return cv2.calcHist([hsv], [0, 1], valid, list(_HIST_BINS), [0, 180, 0, 256]).astype(np.float64)


def collect(root: str, split: str | None = None, exclude: Sequence[int] = (), min_visib: float = 0.1,
            max_crops: int | None = None, seed: int = 0) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per-crop statistics of a BOP split -> ({stat: [N]}, pooled hue-saturation histogram).

    ``split=None``: ``root`` is the split folder itself (e.g. a ``crt6d synth`` output). ``max_crops``
    keeps a random subset (``seed``) of the instances."""
    from crt6d.model.crop import crop_image, square_box_np
    from crt6d.model.data.bop import BopDataset, VisibilityFilter

    ds = BopDataset(root, split)
    filt = VisibilityFilter(min_visib_fract=min_visib)
    excl = {int(o) for o in exclude}
    pairs = [(im, inst) for im, inst in ds.instances(filt)
             if inst.obj_id not in excl and inst.bbox_visib is not None and inst.bbox_visib[2] > 0
             and inst.bbox_visib[3] > 0]
    if max_crops is not None and len(pairs) > max_crops:
        keep = np.sort(np.random.default_rng(seed).choice(len(pairs), max_crops, replace=False))
        pairs = [pairs[i] for i in keep]
    vals: dict[str, list[float]] = {k: [] for k in STATS}
    hist = np.zeros(_HIST_BINS, np.float64)
    cache: dict = {}
    for im, inst in pairs:
        if cache.get("key") != im.key:
            cache = {"key": im.key, "rgb": im.load_rgb()}
        crop = crop_image(cache["rgb"], square_box_np(inst.bbox_visib, 1.2), CROP)
        for k, v in crop_stats(crop).items():
            vals[k].append(v)
        hist += _hs_hist(crop)
    return {k: np.asarray(v, np.float64) for k, v in vals.items()}, hist


def summarise(vals: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """{stat: {median, q25, q75}} (for ``dark``: the fraction in all three); plus ``n``."""
    out: dict = {"n": int(len(vals["brightness"]))}
    for k in STATS:
        v = vals[k]
        if len(v) == 0:
            out[k] = {"median": float("nan"), "q25": float("nan"), "q75": float("nan")}
        elif k == "dark":
            f = float(v.mean())
            out[k] = {"median": f, "q25": f, "q75": f}
        else:
            q25, med, q75 = np.percentile(v, [25, 50, 75])
            out[k] = {"median": float(med), "q25": float(q25), "q75": float(q75)}
    return out


def hist_distance(h1: np.ndarray, h2: np.ndarray) -> float:
    """Bhattacharyya distance of two (unnormalised) histograms, 0..1."""
    a, b = h1.astype(np.float32), h2.astype(np.float32)
    if a.sum() <= 0 or b.sum() <= 0:
        return float("nan")
    return float(cv2.compareHist(a / a.sum(), b / b.sum(), cv2.HISTCMP_BHATTACHARYYA))


def _inside(s1: dict, s2: dict, k: str) -> bool:
    m, lo, hi = s1[k]["median"], s2[k]["q25"], s2[k]["q75"]
    if k == "dark":  # a fraction has no IQR: inside means no more than 10 points (absolute) apart
        return abs(m - s2[k]["median"]) <= 0.10
    return bool(lo <= m <= hi)


def compare(s1: dict, s2: dict) -> dict[str, bool]:
    """{stat: set 1's median inside set 2's IQR} (``dark``: within 10 percentage points)."""
    return {k: _inside(s1, s2, k) for k in STATS}


def _fmt(s: dict, k: str) -> str:
    if k == "dark":
        return f"{100 * s[k]['median']:5.1f} %"
    return f"{s[k]['median']:7.1f} [{s[k]['q25']:6.1f}, {s[k]['q75']:6.1f}]"


def format_table(s1: dict, name1: str, s2: dict | None = None, name2: str = "", dist: float | None = None) -> str:
    w = 26
    head = f"{'statistic':<12} {name1[-w:]:>{w}}"
    if s2 is not None:
        head += f" {name2[-w:]:>{w}}  median1 in IQR2"
    lines = [head, f"{'crops':<12} {s1['n']:>{w}}" + (f" {s2['n']:>{w}}" if s2 is not None else "")]
    inside = compare(s1, s2) if s2 is not None else {}
    for k in STATS:
        row = f"{k:<12} {_fmt(s1, k):>{w}}"
        if s2 is not None:
            row += f" {_fmt(s2, k):>{w}}  {'in' if inside[k] else 'OUT'}"
        lines.append(row)
    if dist is not None:
        lines.append(f"{'hs-hist dist':<12} {dist:>{w}.3f}  (Bhattacharyya, 0 = same colours)")
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="crt6d synth-stats", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="BOP dataset root (with --split) or split folder")
    p.add_argument("--split", help="split folder under --data (e.g. real-dev); none: --data is the split")
    p.add_argument("--compare", help="second BOP set, printed beside the first")
    p.add_argument("--compare-split", help="split folder under --compare")
    p.add_argument("--exclude-objects", type=int, nargs="*", default=[], help="object ids to leave out")
    p.add_argument("--min-visib", type=float, default=0.1, help="minimum visib_fract of a crop (default 0.1)")
    p.add_argument("--max-crops", type=int, help="random subset of at most this many crops per set")
    p.add_argument("--json", help="write the summaries (and the comparison) to this file")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        v1, h1 = collect(args.data, args.split, args.exclude_objects, args.min_visib, args.max_crops)
        s2 = v2 = h2 = None
        if args.compare:
            v2, h2 = collect(args.compare, args.compare_split, args.exclude_objects, args.min_visib, args.max_crops)
    except FileNotFoundError as e:
        print(f"crt6d synth-stats: {e}", file=sys.stderr)
        return 2
    s1 = summarise(v1)
    name1 = args.data + (f"/{args.split}" if args.split else "")
    result: dict = {"set1": {"path": name1, **s1}}
    dist = None
    name2 = ""
    if v2 is not None:
        s2 = summarise(v2)
        name2 = args.compare + (f"/{args.compare_split}" if args.compare_split else "")
        dist = hist_distance(h1, h2)
        result["set2"] = {"path": name2, **s2}
        result["median1_in_iqr2"] = compare(s1, s2)
        result["hs_hist_distance"] = dist
    print(format_table(s1, name1, s2, name2, dist))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
