"""Benchmark anytime refinement on a BOP split: the network's crops/s and ADD(-S)@0.1d with every refinement
step (``until`` = all) beside ``until`` = converged at one or more (min_update_deg, min_update_mm) pairs.

    python scripts/bench_anytime.py --checkpoint model/assets/default.safetensors --data ../shared/lmo \\
        --split real-dev [--split real-val] [--converged 6 12 --converged 10 20] [--repeat 3] [--batch 16]

Every valid target is cropped once from its GT box (``bbox_visib``, as ``crt6d eval --boxes gt``); then the
modes run in turn over the same crops, ``--repeat`` times interleaved, each timing only the inference core
(:meth:`crt6d.model.inference.InferenceCore.run`: backbone, coarse head, refiners, verification head) in
batches of ``--batch``, as the service's batcher feeds it. Converged crops leave the batch after the step
that moved them less than both thresholds, so later steps run on fewer crops. Printed: one markdown row per
mode with the mean steps, the stop reasons, crops/s of wall time and crops per CPU-second of this process
(medians over the repeats; the CPU figure counts the work itself and barely moves when other processes
share the cores, the wall figure does), and ADD(-S)@0.1d per iteration (a stopped crop keeps its pose),
with the difference to ``all`` at the last iteration in points. Throughput depends on the machine and its
load: say which when you quote it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np


def load_split(core, data: Path, split: str):
    """(CropInputs of every valid target's GT box, their requests, the split's targets) of one split."""
    from crt6d.model.data.bop import BopDataset
    from crt6d.model.eval.run import gt_requests, objects_from_checkpoint, scoring_objects, split_targets
    from crt6d.model.inference import CropInput

    ds = BopDataset(data, split)
    known = set(int(o) for o in core.objects.obj_ids)
    st = split_targets(ds, known)
    bboxes = {(im.scene_id, im.im_id, inst.gt_id): inst.bbox_visib for im in st.images.values() for inst in im.instances}
    requests = gt_requests(st.gts, st.valid, bboxes, 0.0, 0)
    objs, _ = scoring_objects(ds, sorted(known), None, objects_from_checkpoint(core.objects))
    crops = []
    cache = {}
    for r in requests:
        key = (r.scene_id, r.im_id)
        if key not in cache:
            cache = {key: st.images[key].load_rgb()}
        (crop,), (box,) = core.crop(cache[key], [r.bbox])
        crops.append(CropInput(crop, core.objects.index_of(r.obj_id), box, np.asarray(st.images[key].K, np.float64),
                               core.n_refiners, bbox=np.asarray(r.bbox, np.float64)))
    return crops, requests, st, objs


def run_mode(core, crops, batch: int, until: str, deg: float, mm: float):
    """(outputs, network wall seconds, network CPU seconds of this process) of one pass over ``crops``."""
    for c in crops:
        c.until, c.min_update_deg, c.min_update_mm = until, deg, mm
    outs, total, cpu = [], 0.0, 0.0
    for b0 in range(0, len(crops), batch):
        part = crops[b0:b0 + batch]
        t0, c0 = time.perf_counter(), time.process_time()
        o, _ = core.run(part)
        total += time.perf_counter() - t0
        cpu += time.process_time() - c0
        outs += o
    return outs, total, cpu


def accuracy(outs, requests, st, objs, n_iter: int) -> list[float]:
    """ADD(-S)@0.1d (percent) per iteration; a crop that stopped keeps its last pose."""
    from crt6d.model.eval.scoring import add_type_metrics, pair_requests

    res = []
    for it in range(n_iter + 1):
        R = np.stack([o.R[min(it, len(o.R) - 1)] for o in outs])
        t = np.stack([o.t[min(it, len(o.t) - 1)] for o in outs])
        res.append(add_type_metrics(pair_requests(requests, R, t, st.groups_gt, objs), objs)["overall"].get("add_s_0.1d", 0.0))
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, default=None, help="default: the bundled model")
    p.add_argument("--data", type=Path, required=True, help="BOP dataset root")
    p.add_argument("--split", action="append", required=True, help="split folder(s) under --data, pooled")
    p.add_argument("--converged", type=float, nargs=2, action="append", metavar=("DEG", "MM"),
                   help="a converged mode's min_update_deg and min_update_mm (repeatable; default: the "
                        "service's, 6 12)")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", default="auto")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--json", type=Path, default=None, help="also write the rows as JSON")
    args = p.parse_args(argv)
    import torch

    from crt6d.model.checkpoint import default_checkpoint_path
    from crt6d.model.inference import InferenceCore

    if args.threads:
        torch.set_num_threads(args.threads)
    ckpt = args.checkpoint or default_checkpoint_path()
    core, _ = InferenceCore.from_checkpoint(ckpt, device=args.device, precision=args.precision)
    crops, requests, splits = [], [], []
    for split in args.split:
        c, r, st, objs = load_split(core, args.data, split)
        splits.append((split, len(crops), len(c), st, objs))
        crops += c
        requests += r
    from crt6d.service.core import DEFAULT_MIN_UPDATE_DEG, DEFAULT_MIN_UPDATE_MM

    pairs = args.converged or [(DEFAULT_MIN_UPDATE_DEG, DEFAULT_MIN_UPDATE_MM)]
    modes = [("all", 0.0, 0.0)] + [("converged", d, m) for d, m in pairs]
    core.warmup((1, args.batch))
    times, cpus = defaultdict(list), defaultdict(list)
    outputs = {}
    for _ in range(args.repeat):
        for mode in modes:
            outs, sec, cpu = run_mode(core, crops, args.batch, *mode)
            times[mode].append(len(crops) / sec)
            cpus[mode].append(len(crops) / cpu)
            outputs[mode] = outs
    rows = []
    n = core.n_refiners
    for mode in modes:
        outs = outputs[mode]
        acc = {}
        for split, a, k, st, objs in splits:
            acc[split] = accuracy(outs[a:a + k], requests[a:a + k], st, objs, n)
        # pooled over the splits: weighted by their targets
        weights = [k for _, _, k, _, _ in splits]
        pooled = [float(np.average([acc[s][it] for s, *_ in splits], weights=weights)) for it in range(n + 1)]
        reasons = defaultdict(int)
        for o in outs:
            reasons[o.stop_reason] += 1
        rows.append({"until": mode[0], "min_update_deg": mode[1], "min_update_mm": mode[2],
                     "mean_steps": float(np.mean([o.iterations_run for o in outs])), "stop_reasons": dict(reasons),
                     "crops_per_s": float(np.median(times[mode])), "crops_per_s_runs": times[mode],
                     "crops_per_cpu_s": float(np.median(cpus[mode])), "crops_per_cpu_s_runs": cpus[mode],
                     "add_s_0.1d": pooled, "per_split": acc})
    base = rows[0]
    print(f"\nmachine: {platform.machine()}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}, torch threads "
          f"{torch.get_num_threads()}, precision {core.precision}; checkpoint {Path(ckpt).name}; splits "
          f"{' + '.join(args.split)} ({len(crops)} crops, GT boxes); batch {args.batch}; {args.repeat} runs per mode, "
          "interleaved\n")
    print("| until | min update (deg, mm) | mean steps | stops | crops/s (median) | runs | crops per CPU-s (median) "
          "| ADD(-S)@0.1d per iteration | last vs all (points) | crops/s vs all | per CPU-s vs all |")
    print("|---|---|---:|---|---:|---|---:|---|---:|---:|---:|")
    for r in rows:
        thr = "-" if r["until"] == "all" else f"{r['min_update_deg']:g}, {r['min_update_mm']:g}"
        print(f"| {r['until']} | {thr} | {r['mean_steps']:.2f} | "
              f"{', '.join(f'{k} {v}' for k, v in sorted(r['stop_reasons'].items()))} | {r['crops_per_s']:.1f} | "
              f"{' / '.join(f'{v:.1f}' for v in r['crops_per_s_runs'])} | {r['crops_per_cpu_s']:.2f} | "
              f"{' / '.join(f'{v:.1f}' for v in r['add_s_0.1d'])} | {r['add_s_0.1d'][-1] - base['add_s_0.1d'][-1]:+.2f} | "
              f"{r['crops_per_s'] / base['crops_per_s']:.2f}x | {r['crops_per_cpu_s'] / base['crops_per_cpu_s']:.2f}x |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
