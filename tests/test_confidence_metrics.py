"""The confidence metrics of ``crt6d eval`` (AUROC, ECE, top-quarter hit rate, reliability plot) against
brute-force hand computations on small arrays."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from crt6d.model.eval import confidence as C


def brute_auroc(conf, hits):
    """P(a random hit scores above a random miss), ties 1/2: every (hit, miss) pair counted."""
    pos = [c for c, h in zip(conf, hits) if h]
    neg = [c for c, h in zip(conf, hits) if not h]
    wins = sum(1.0 if p > n else 0.5 if p == n else 0.0 for p, n in itertools.product(pos, neg))
    return wins / (len(pos) * len(neg))


def brute_ece(conf, hits, bins=10):
    total = 0.0
    for b in range(bins):
        lo, hi = b / bins, (b + 1) / bins
        members = [(c, h) for c, h in zip(conf, hits) if (lo <= c < hi) or (b == bins - 1 and c == 1.0)]
        if members:
            mc = sum(c for c, _ in members) / len(members)
            acc = sum(h for _, h in members) / len(members)
            total += len(members) / len(conf) * abs(mc - acc)
    return total


def test_auroc_by_hand():
    conf = [0.9, 0.8, 0.7, 0.6, 0.55, 0.4, 0.3, 0.1]
    hits = [1, 1, 0, 1, 0, 0, 1, 0]
    # hits at 0.9, 0.8, 0.6, 0.3 against misses at 0.7, 0.55, 0.4, 0.1: 4 + 4 + 3 + 1 = 12 of 16 pairs
    assert C.auroc(conf, hits) == pytest.approx(12 / 16)
    assert C.auroc([0.2, 0.9], [0, 1]) == 1.0
    assert C.auroc([0.2, 0.9], [1, 0]) == 0.0
    assert C.auroc([0.5, 0.5, 0.5], [1, 0, 0]) == 0.5  # ties count one half
    assert C.auroc([0.1, 0.2], [1, 1]) is None and C.auroc([0.1, 0.2], [0, 0]) is None


def test_auroc_and_ece_match_brute_force_on_random_arrays():
    rng = np.random.default_rng(0)
    for n in (5, 17, 60):
        conf = np.round(rng.uniform(0, 1, n), 1)  # rounded: many ties, and values exactly on bin edges
        conf[0] = 1.0
        hits = (rng.uniform(0, 1, n) < conf).astype(int)
        hits[:2] = [0, 1]
        assert C.auroc(conf, hits) == pytest.approx(brute_auroc(conf, hits))
        assert C.ece(conf, hits) == pytest.approx(brute_ece(conf, hits))


def test_ece_by_hand_and_bins():
    conf = [0.05, 0.05, 0.95, 0.95, 1.0, 0.5]
    hits = [0, 0, 1, 1, 0, 1]
    # bin 0: conf 0.05, acc 0 -> 0.05 x 2/6; bin 5: 0.5 vs 1 -> 0.5 x 1/6;
    # bin 9 (closed at 1): conf (0.95+0.95+1)/3, acc 2/3
    expect = 2 / 6 * 0.05 + 1 / 6 * 0.5 + 3 / 6 * abs((0.95 + 0.95 + 1.0) / 3 - 2 / 3)
    assert C.ece(conf, hits) == pytest.approx(expect)
    bins = C.reliability_bins(conf, hits)
    assert [b["n"] for b in bins] == [2, 0, 0, 0, 0, 1, 0, 0, 0, 3]
    assert bins[1]["hit_rate"] is None and bins[9]["hit_rate"] == pytest.approx(2 / 3)
    assert C.ece([0.3] * 10, [1, 1, 1] + [0] * 7) == pytest.approx(0.0)


def test_top_quarter():
    conf = [0.1, 0.9, 0.8, 0.2, 0.7, 0.3, 0.6, 0.4]
    hits = [0, 1, 0, 0, 1, 0, 0, 1]
    assert C.top_fraction_hit_rate(conf, hits) == pytest.approx(0.5)  # top 2: 0.9 (hit), 0.8 (miss)
    assert C.top_fraction_hit_rate(conf[:5], hits[:5]) == pytest.approx(1 / 2)  # ceil(5/4) = 2
    assert C.top_fraction_hit_rate([0.5, 0.5, 0.5, 0.5], [1, 0, 0, 0]) == 1.0  # ties: the earlier first
    b = C.block(conf, hits)
    assert b["hit_rate"] == pytest.approx(3 / 8) and b["top_quarter_over_all"] == pytest.approx(0.5 / (3 / 8))
    assert b["n"] == 8 and b["hits"] == 3


def test_nan_confidences_are_left_out():
    assert C.auroc([0.1, math.nan, 0.9], [0, 1, 1]) == 1.0
    assert C.block([math.nan], [1])["n"] == 0


def test_report_plot_and_pooling(tmp_path):
    rng = np.random.default_rng(1)
    conf = rng.uniform(0, 1, (40, 3))
    hits = (rng.uniform(0, 1, (40, 3)) < conf).astype(int)
    rep = C.report(conf, hits)
    assert list(rep) == ["0", "1", "2"]
    assert rep["2"]["auroc"] == pytest.approx(brute_auroc(conf[:, 2], hits[:, 2]))
    png = C.reliability_png(tmp_path / "r.png", rep, "test")
    import cv2

    img = cv2.imread(str(png))
    assert img is not None and img.shape[1] > 3 * 300
    summaries = []
    for sl in (slice(0, 15), slice(15, 40)):
        s = {"confidence": {"per_estimate": {"confidence": conf[sl].tolist(), "hit": hits[sl].tolist()}}}
        path = tmp_path / f"s{sl.start}.json"
        path.write_text(json.dumps(s))
        summaries.append(path)
    pooled = C.pooled([json.loads(p.read_text()) for p in summaries])
    assert pooled["1"]["auroc"] == pytest.approx(rep["1"]["auroc"])
    assert pooled["1"]["ece"] == pytest.approx(rep["1"]["ece"])
    assert C.main([*map(str, summaries), "--png", str(tmp_path / "pool.png")]) == 0
    assert (tmp_path / "pool.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="no per-estimate"):
        C.pooled([{"confidence": {"available": False}}])
