"""Training-loader throughput (crops/s) over a BOP dataset, for batch sizes x workers x crop sizes.

    crt6d synth --out /tmp/synth/train_pbr --scenes 2 --images-per-scene 10 --workers 1
    python scripts/bench_loader.py --data /tmp/synth/train_pbr [--batches 8] [--no-augment]

Each cell: a fresh loader (persistent workers), one warm-up batch (worker start-up excluded), then
``--batches`` timed batches, crossing epoch boundaries as needed. Also prints the per-sample cost split
(image decode vs. the rest) measured in-process. Numbers depend on how many of the cores are free.
"""

from __future__ import annotations

import argparse
import itertools
import os
import time
from pathlib import Path

import torch

from crt6d.model.data.augment import AugmentConfig
from crt6d.model.data.bop import BopDataset
from crt6d.model.data.dataset import SampleConfig, TrainSamples, build_train_loader
from crt6d.model.objects import ObjectSet


def _batches(loader):
    """Endless stream of batches: one pass of the loader per epoch."""
    while True:
        yield from loader


def bench_cell(ds, objects, batch, workers, size, n_batches, augment) -> float:
    cfg = SampleConfig(input_size=size, augment=AugmentConfig() if augment else None)
    loader = build_train_loader(ds, objects, batch_size=batch, workers=workers, seed=0, config=cfg)
    it = _batches(loader)
    next(it)  # warm-up: worker start-up and first prefetch
    t0 = time.perf_counter()
    n = sum(b["image"].shape[0] for b in itertools.islice(it, n_batches))
    dt = time.perf_counter() - t0
    del it, loader
    return n / dt


def per_sample_split(ds, objects, size, augment, n=40) -> tuple[float, float]:
    """(ms image decode, ms everything else) per sample, in this process."""
    s = TrainSamples(ds, objects, SampleConfig(input_size=size, augment=AugmentConfig() if augment else None))
    n = min(n, len(s))
    t0 = time.perf_counter()
    for i in range(n):
        s.record(i)[1].load_rgb()
    t_load = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    for i in range(n):
        s[i]
    t_all = (time.perf_counter() - t0) / n
    return 1e3 * t_load, 1e3 * (t_all - t_load)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="BOP split folder (e.g. made by crt6d synth)")
    p.add_argument("--models", type=Path, default=None, help="models folder (default: found near --data)")
    p.add_argument("--batches", type=int, default=8, help="timed batches per cell")
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[16, 32])
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    p.add_argument("--no-augment", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(1)

    ds = BopDataset(args.data)
    objects = ObjectSet.from_bop_models(ds.models_dir(args.models), obj_ids=ds.obj_ids())
    n_inst = len(TrainSamples(ds, objects, SampleConfig()))
    aug = not args.no_augment
    print(f"dataset {ds.split_root}: {len(ds)} images, {n_inst} training instances; "
          f"augment={'on' if aug else 'off'}; cores={os.cpu_count()}; load avg {os.getloadavg()[0]:.1f}")
    for size in args.sizes:
        ld, rest = per_sample_split(ds, objects, size, aug)
        print(f"  {size}px, one sample in-process: decode {ld:.1f} ms + sample/augment {rest:.1f} ms")
    print()
    head = f"{'size':>5} {'batch':>5} | " + " | ".join(f"{w} workers" for w in args.workers)
    print(head + "\n" + "-" * len(head))
    for size in args.sizes:
        for batch in args.batch_sizes:
            cells = [bench_cell(ds, objects, batch, w, size, args.batches, aug) for w in args.workers]
            print(f"{size:>5} {batch:>5} | " + " | ".join(f"{c:>7.1f}/s" for c in cells), flush=True)
    print("\ncrops/s after one warm-up batch; each cell a fresh loader.")


if __name__ == "__main__":
    main()
