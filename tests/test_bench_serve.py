"""scripts/bench_serve.py's aggregation of repeated cells (pure functions; the benchmark itself runs in
tests/test_gpu_check.py's dry run)."""

from __future__ import annotations

import pytest


@pytest.fixture
def bench(script):
    return script("bench_serve")


def _run(transport, clients, crops, around, rep, errors=0, rejected=0):
    return {"transport": transport, "batching": "on", "max_batch": 16, "clients": clients, "repeat": rep,
            "crops_per_s": crops, "p50_ms": 100.0 + rep, "errors": errors, "rejected": rejected,
            "offline_around_cell": around}


def test_repeated_cells_give_medians_and_drift_corrected_ratios(bench):
    rows = [_run("rest", 16, 80.0, 100.0, 0, rejected=2), _run("grpc", 16, 60.0, 100.0, 0),
            _run("rest", 16, 40.0, 50.0, 1, errors=1, rejected=3), _run("grpc", 16, 45.0, 50.0, 1),
            _run("rest", 16, 90.0, 100.0, 2), _run("grpc", 16, 70.0, 100.0, 2)]
    table = bench._cells_table(rows)
    assert [(r["transport"], r["runs"]) for r in table] == [("rest", 3), ("grpc", 3)]
    rest, grpc = table
    assert rest["crops_per_s"] == 80.0 and rest["p50_ms"] == 101.0  # medians
    assert rest["errors"] == 1 and rest["rejected"] == 5  # totals
    assert rest["served_over_around"] == pytest.approx(0.8)  # median of 0.8, 0.8, 0.9
    assert grpc["served_over_around"] == pytest.approx(0.7)  # median of 0.6, 0.9, 0.7
    assert rest["clients"] == 16 and rest["max_batch"] == 16


def test_overload_against_16_clients_is_drift_corrected(bench):
    table = bench._cells_table([_run("rest", 16, 80.0, 100.0, 0), _run("rest", 16, 40.0, 50.0, 1)])
    runs = [{"clients": 64, "goodput_crops_per_s": 72.0, "offline_around": 100.0, "failed": 0},
            {"clients": 64, "goodput_crops_per_s": 36.0, "offline_around": 50.0, "failed": 1}]
    o = bench._median_row(runs)
    o["runs"] = runs
    assert o["failed"] == 1 and o["goodput_crops_per_s"] == pytest.approx(54.0)
    line = bench._overload_vs_16(o, table)
    assert "0.90x" in line  # 0.72 of the offline figure against 0.80
    assert bench._overload_vs_16(o, []) == ""
