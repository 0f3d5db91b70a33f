"""How well the pose confidence ranks and is calibrated: AUROC, expected calibration error, the hit rate of
the most confident quarter, and the reliability plot (PNG, OpenCV only).

A *hit* is a pose within 0.1 d ADD(-S) of its ground truth (the confidence's definition,
:mod:`crt6d.model.verifier`); an estimate that was paired with no GT target counts as a miss.

- :func:`auroc`: the probability that a random hit scores above a random miss, ties counting one half
  (Mann-Whitney U over the average ranks); None when there are no hits or no misses.
- :func:`ece`: 10 equal-width bins over [0, 1] (the last one closed), sum over bins of
  (bin size / n) x |mean confidence - hit rate|.
- :func:`top_fraction_hit_rate`: the hit rate of the ceil(n / 4) most confident poses (sorted by
  decreasing confidence; among equal confidences the earlier estimate first).

``python -m crt6d.model.eval.confidence SUMMARY.json [SUMMARY2.json ...] [--png FILE]`` pools the
per-estimate confidences and hits of ``crt6d eval`` summaries (e.g. real-dev and real-val) and prints
the same numbers for the pool.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

N_BINS = 10
TOP_FRACTION = 0.25


def _arrays(conf, hits) -> tuple[np.ndarray, np.ndarray]:
    c = np.asarray(conf, np.float64).reshape(-1)
    h = np.asarray(hits, np.float64).reshape(-1)
    if c.shape != h.shape:
        raise ValueError(f"{c.size} confidences for {h.size} hits")
    keep = np.isfinite(c)
    return c[keep], (h[keep] > 0.5).astype(np.float64)


def auroc(conf, hits) -> float | None:
    """Area under the ROC curve of ``conf`` for ``hits`` (ties count 1/2); None without both classes."""
    c, h = _arrays(conf, hits)
    n_pos, n_neg = int(h.sum()), int((1 - h).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    order = np.argsort(c, kind="mergesort")
    ranks = np.empty(len(c), np.float64)
    sorted_c = c[order]
    i = 0
    while i < len(c):  # average rank (1-based) of each run of equal confidences
        j = i
        while j + 1 < len(c) and sorted_c[j + 1] == sorted_c[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2.0 + 1.0
        i = j + 1
    u = ranks[h == 1].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))


def reliability_bins(conf, hits, n_bins: int = N_BINS) -> list[dict]:
    """Per equal-width bin: ``lo``, ``hi``, ``n``, ``mean_confidence``, ``hit_rate`` (None when empty)."""
    c, h = _arrays(conf, hits)
    idx = np.minimum((c * n_bins).astype(np.int64), n_bins - 1).clip(0, n_bins - 1)
    out = []
    for b in range(n_bins):
        m = idx == b
        n = int(m.sum())
        out.append({"lo": b / n_bins, "hi": (b + 1) / n_bins, "n": n,
                    "mean_confidence": float(c[m].mean()) if n else None,
                    "hit_rate": float(h[m].mean()) if n else None})
    return out


def ece(conf, hits, n_bins: int = N_BINS) -> float | None:
    """Expected calibration error over ``n_bins`` equal-width bins; None for no estimates."""
    c, _ = _arrays(conf, hits)
    if len(c) == 0:
        return None
    return float(sum(b["n"] / len(c) * abs(b["mean_confidence"] - b["hit_rate"])
                     for b in reliability_bins(conf, hits, n_bins) if b["n"]))


def top_fraction_hit_rate(conf, hits, fraction: float = TOP_FRACTION) -> float | None:
    """Hit rate of the ceil(fraction x n) most confident estimates; None for no estimates."""
    c, h = _arrays(conf, hits)
    if len(c) == 0:
        return None
    k = max(1, math.ceil(fraction * len(c)))
    order = np.argsort(-c, kind="mergesort")
    return float(h[order[:k]].mean())


def block(conf, hits) -> dict:
    """The numbers ``crt6d eval`` reports for one iteration (rates in [0, 1])."""
    c, h = _arrays(conf, hits)
    hit_rate = float(h.mean()) if len(h) else None
    top = top_fraction_hit_rate(c, h)
    return {"n": int(len(c)), "hits": int(h.sum()), "hit_rate": hit_rate,
            "mean_confidence": float(c.mean()) if len(c) else None,
            "auroc": auroc(c, h), "ece": ece(c, h), "top_quarter_hit_rate": top,
            "top_quarter_over_all": (top / hit_rate) if (top is not None and hit_rate) else None,
            "bins": reliability_bins(c, h)}


def report(conf: np.ndarray, hits: np.ndarray) -> dict:
    """conf, hits [N,T] -> {iteration: :func:`block`}."""
    conf, hits = np.asarray(conf, np.float64), np.asarray(hits, np.float64)
    return {str(it): block(conf[:, it], hits[:, it]) for it in range(conf.shape[1])}


# --------------------------------------------------------------------------------------------- plot
_COLOURS = [(200, 120, 40), (60, 160, 60), (40, 110, 220), (160, 60, 170), (30, 170, 200), (120, 120, 120)]


def reliability_png(path: str | Path, per_iteration: dict, title: str = "") -> Path:
    """Draw one reliability diagram per iteration (``per_iteration``: {iteration: :func:`block`}) side by
    side: per bin, the hit rate (bar) against the bin's confidence range, the diagonal of perfect
    calibration, the mean confidence (dot), and each bin's share of the poses (grey, below)."""
    import cv2

    its = list(per_iteration)
    W, H, pad = 300, 330, 40
    img = np.full((H + 95, pad + len(its) * (W + pad), 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    if title:
        cv2.putText(img, title, (pad, 22), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    for j, it in enumerate(its):
        d = per_iteration[it]
        x0, y0, side = pad + j * (W + pad), 60, W - 20
        X = lambda v: int(round(x0 + v * side))  # noqa: E731
        Y = lambda v: int(round(y0 + (1 - v) * side))  # noqa: E731
        cv2.rectangle(img, (X(0), Y(1)), (X(1), Y(0)), (0, 0, 0), 1)
        for k in range(1, 10):
            cv2.line(img, (X(k / 10), Y(0)), (X(k / 10), Y(1)), (235, 235, 235), 1)
            cv2.line(img, (X(0), Y(k / 10)), (X(1), Y(k / 10)), (235, 235, 235), 1)
        n = max(1, d["n"])
        colour = _COLOURS[j % len(_COLOURS)]
        for b in d["bins"]:
            if not b["n"]:
                continue
            share = b["n"] / n
            cv2.rectangle(img, (X(b["lo"]) + 2, Y(0) - int(share * side * 0.25)), (X(b["hi"]) - 2, Y(0)),
                          (200, 200, 200), -1)
            cv2.rectangle(img, (X(b["lo"]) + 3, Y(b["hit_rate"])), (X(b["hi"]) - 3, Y(0)), colour, 2)
            cv2.circle(img, (X(b["mean_confidence"]), Y(b["hit_rate"])), 3, (0, 0, 0), -1)
        cv2.line(img, (X(0), Y(0)), (X(1), Y(1)), (0, 0, 200), 1, cv2.LINE_AA)
        fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
        cv2.putText(img, f"iteration {it}: n {d['n']}, hits {d['hits']}", (x0, 50), font, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
        cv2.putText(img, f"AUROC {fmt(d['auroc'])}  ECE {fmt(d['ece'])}", (x0, Y(0) + 22), font, 0.45,
                    (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, f"top 1/4 {fmt(d['top_quarter_hit_rate'])} vs all {fmt(d['hit_rate'])}", (x0, Y(0) + 42),
                    font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "x: confidence, y: hit rate (ADD(-S) < 0.1 d); grey: share of poses per bin (x4)",
                (pad, img.shape[0] - 8), font, 0.4, (80, 80, 80), 1, cv2.LINE_AA)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")
    return path


def format_report(per_iteration: dict) -> str:
    fmt = lambda v, p=3: "-" if v is None else f"{v:.{p}f}"  # noqa: E731
    lines = ["iter      n  hits  hit rate  mean conf  AUROC    ECE  top 1/4  top/all"]
    for it, d in per_iteration.items():
        lines.append(f"{it:>4}  {d['n']:>5}  {d['hits']:>4}  {fmt(d['hit_rate']):>8}  {fmt(d['mean_confidence']):>9}  "
                     f"{fmt(d['auroc']):>5}  {fmt(d['ece']):>5}  {fmt(d['top_quarter_hit_rate']):>7}  "
                     f"{fmt(d['top_quarter_over_all'], 2):>7}")
    return "\n".join(lines)


def pooled(summaries: Sequence[dict]) -> dict:
    """Pool the per-estimate confidences and hits of several ``crt6d eval`` summaries."""
    confs, hits = [], []
    for s in summaries:
        c = (s.get("confidence") or {}).get("per_estimate")
        if not c:
            raise ValueError("a summary has no per-estimate confidences (its checkpoint has no verification head?)")
        confs.append(np.asarray(c["confidence"], np.float64))
        hits.append(np.asarray(c["hit"], np.float64))
    T = min(c.shape[1] for c in confs)
    return report(np.concatenate([c[:, :T] for c in confs]), np.concatenate([h[:, :T] for h in hits]))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m crt6d.model.eval.confidence", description=__doc__.split("\n\n")[0])
    p.add_argument("summaries", nargs="+", type=Path, help="crt6d eval --summary files")
    p.add_argument("--png", type=Path, default=None, help="write the pooled reliability plot here")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = p.parse_args(argv)
    try:
        rep = pooled([json.loads(s.read_text()) for s in args.summaries])
    except (OSError, ValueError, KeyError) as e:
        print(f"confidence: {e}", file=sys.stderr)
        return 1
    if args.png is not None:
        reliability_png(args.png, rep, "pooled: " + " + ".join(s.name for s in args.summaries))
    print(json.dumps(rep, indent=1) if args.json else format_report(rep))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
