"""Plot a ``crt6d train`` log.csv as a PNG (OpenCV only): rotation and translation error of the training
batches per refinement iteration against the step, smoothed with a running mean.

    python scripts/plot_train_log.py RUN/log.csv --out curves.png [--window 20]

When a run was resumed, steps logged after its last checkpoint appear twice in log.csv; the later row
(the resumed run's) wins.
"""

from __future__ import annotations

import argparse
import csv
import sys

import cv2
import numpy as np

COLOURS = [(60, 60, 220), (40, 170, 40), (220, 120, 30), (160, 40, 160), (30, 160, 200)]


def read_log(path: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    rows: dict[int, dict] = {}
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            rows[int(r["step"])] = r
    steps = np.array(sorted(rows))
    cols = {k: np.array([float(rows[s][k]) for s in steps]) for k in rows[steps[0]] if k != "step"}
    return steps, cols


def smooth(y: np.ndarray, w: int) -> np.ndarray:
    if w <= 1 or len(y) < w:
        return y
    c = np.cumsum(np.insert(y, 0, 0.0))
    out = (c[w:] - c[:-w]) / w
    return np.concatenate([np.full(w - 1, out[0]), out])


def panel(steps, series: dict[str, np.ndarray], title: str, w: int = 640, h: int = 300) -> np.ndarray:
    img = np.full((h, w, 3), 255, np.uint8)
    l, r, t, b = 60, 20, 30, 40
    ys = np.concatenate(list(series.values()))
    y0, y1 = 0.0, float(np.nanmax(ys)) * 1.05 or 1.0
    x0, x1 = float(steps[0]), float(max(steps[-1], steps[0] + 1))

    def px(x, y):
        return (int(l + (x - x0) / (x1 - x0) * (w - l - r)), int(h - b - (y - y0) / (y1 - y0) * (h - t - b)))

    cv2.rectangle(img, (l, t), (w - r, h - b), (0, 0, 0), 1)
    for i in range(5):
        y = y0 + (y1 - y0) * i / 4
        cv2.putText(img, f"{y:.0f}", (5, px(x0, y)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        x = x0 + (x1 - x0) * i / 4
        cv2.putText(img, f"{x:.0f}", (px(x, y0)[0] - 15, h - b + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    for k, (name, y) in enumerate(series.items()):
        pts = np.array([px(a, v) for a, v in zip(steps, y)], np.int32)
        cv2.polylines(img, [pts], False, COLOURS[k % len(COLOURS)], 1, cv2.LINE_AA)
        cv2.putText(img, name, (l + 10 + 80 * k, t - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, COLOURS[k % len(COLOURS)], 1)
    cv2.putText(img, title, (w - r - 230, h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    return img


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log")
    ap.add_argument("--out", required=True)
    ap.add_argument("--window", type=int, default=20, help="running-mean window in logged rows")
    args = ap.parse_args(argv)
    steps, cols = read_log(args.log)
    n_t = sum(1 for k in cols if k.startswith("re") and k.endswith("_deg"))
    if not n_t:
        print(f"{args.log}: no re*_deg columns", file=sys.stderr)
        return 2
    rot = {f"iter {i}": smooth(cols[f"re{i}_deg"], args.window) for i in range(n_t)}
    tra = {f"iter {i}": smooth(cols[f"te{i}_mm"], args.window) for i in range(n_t)}
    img = np.vstack([panel(steps, rot, "rotation error (deg) vs step"), panel(steps, tra, "translation error (mm) vs step")])
    cv2.imwrite(args.out, img)
    print(f"wrote {args.out} ({len(steps)} logged steps, {steps[0]}..{steps[-1]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
