"""`crt6d info` and `crt6d bench-model` as a user runs them."""

import json
import subprocess
import sys


def run(*args):
    p = subprocess.run([sys.executable, "-m", "crt6d.client.cli", *args], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    return p.stdout


def test_info_paper_preset():
    d = json.loads(run("info", "--preset", "paper", "--json"))
    c = d["config"]
    assert (c["backbone"], c["input_size"], c["n_keypoints"], c["n_refiners"], c["n_heads"], c["n_points"], c["n_levels"]) \
        == ("resnet34", 256, 64, 3, 8, 4, 4)
    # torchvision ResNet-34 alone is ~21.8 M parameters and ~9.6 GFLOPs at 256 px (with our pyramid projections)
    assert 9.5 < d["gflops_backbone"] < 10.5 and d["gflops_per_crop"] > d["gflops_backbone"]
    assert 30e6 < d["parameters"] < 40e6


def test_info_rejects_unknown_preset():
    p = subprocess.run([sys.executable, "-m", "crt6d.client.cli", "info", "--preset", "nope"], capture_output=True, text=True)
    assert p.returncode == 2 and "unknown preset" in p.stderr


def test_bench_model_prints_a_table():
    out = run("bench-model", "--preset", "tiny", "--batch", "1", "2", "--iters", "1", "--warmup", "1", "--precision", "fp32")
    rows = [l for l in out.splitlines() if l.startswith("| fp32")]
    assert len(rows) == 2 and "refiner 3" in out


def test_bench_model_with_several_workers():
    d = json.loads(run("bench-model", "--preset", "tiny", "--batch", "2", "--iters", "2", "--warmup", "1",
                       "--precision", "fp32", "--workers", "2", "--threads", "1", "--json"))
    assert "x 2 workers" in d["machine"]
    (row,) = d["rows"]
    assert row["workers"] == 2 and row["crops_per_s"] > 0 and row["ms_per_batch"] > 0
