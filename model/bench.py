"""``crt6d bench-model``: offline network throughput.

For each precision (fp32, bf16 autocast on CPU; fp32, fp16, bf16 on CUDA) and batch size, times the
backbone (``encode``) and the cascade (``decode`` with 0..N refiners) separately, and prints crops/s
plus the share of time in the backbone, the coarse head and each refiner (refiner i's time is
decode(n_iter=i) - decode(n_iter=i-1)). With ``--workers N`` the crops/s and ms/batch columns are of N
threads each running whole batches at once (``crt6d serve --model-workers N``; each with ``--threads``
torch threads, default cores / N), the shares stay those of one batch alone. Everything runs through the served inference core
(:mod:`crt6d.model.inference`: crop packing, channels_last, autocast, inference_mode); crops/s is its
whole batch call (uint8 crops in, trajectories out). Random weights (throughput does not depend on them).
"""

from __future__ import annotations

import argparse
import json
import time


def _timeit(fn, sync, warmup: int, iters: int) -> float:
    for _ in range(warmup):
        fn()
    sync()
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    sync()
    return (time.perf_counter() - t0) / iters


def concurrent_time(fn, workers: int, iters: int) -> float:
    """Seconds per call of ``fn`` with ``workers`` threads calling it ``iters`` times each at once (total
    wall time / (workers * iters))."""
    import threading

    start = threading.Barrier(workers + 1)

    def loop():
        start.wait()
        for _ in range(iters):
            fn()

    ts = [threading.Thread(target=loop) for _ in range(workers)]
    for t in ts:
        t.start()
    start.wait()
    t0 = time.perf_counter()
    for t in ts:
        t.join()
    return (time.perf_counter() - t0) / (workers * iters)


def bench(preset: str = "cpu", batches=(1, 8, 32), device: str = "cpu", precisions=None, warmup: int = 2,
          iters: int = 5, min_seconds: float = 0.0, compile: str = "off", workers: int = 1) -> list[dict]:
    import numpy as np
    import torch

    from crt6d.model.config import get_preset
    from crt6d.model.inference import InferenceCore, resolve_device
    from crt6d.model.network import build_model
    from crt6d.model.objects import cube_object_set

    config = get_preset(preset)
    objects = cube_object_set(config.n_keypoints)
    dev = resolve_device(device)
    model = build_model(config, objects)
    if precisions is None:
        precisions = ["fp32", "bf16"] if dev.type == "cpu" else ["fp32", "fp16", "bf16"]
    rows = []
    for prec in precisions:
        core = InferenceCore(model, objects, dev, prec, compile=compile)  # the served path: channels_last, autocast
        for B in batches:
            crops = core.dummy_inputs(B)
            for c in crops:  # coarse start for every crop, random pixels
                c.init_R = c.init_t = None
                c.crop = np.random.default_rng(B).integers(0, 256, c.crop.shape, dtype=np.uint8)
            imgs = core.pack([c.crop for c in crops])
            K = torch.as_tensor(np.stack([c.K for c in crops]), dtype=torch.float32, device=dev)
            box = torch.as_tensor(np.stack([c.box for c in crops]), dtype=torch.float32, device=dev)
            idx = torch.zeros(B, dtype=torch.long, device=dev)
            feats = core.encode(imgs)
            n_it = max(iters, 1)
            t_enc = _timeit(lambda: core.encode(imgs), core.sync, warmup, n_it)
            if min_seconds and t_enc * n_it < min_seconds:
                n_it = max(n_it, int(min_seconds / max(t_enc, 1e-6)))
            t_dec = [_timeit(lambda k=k: core.decode(feats, idx, box, K, n_iter=k), core.sync, warmup, n_it)
                     for k in range(core.n_refiners + 1)]
            t_full = _timeit(lambda: core.run(crops), core.sync, warmup, n_it)
            ms_batch = 1e3 * t_full
            if workers > 1:
                concurrent_time(lambda: core.run(crops), workers, max(warmup, 1))  # every thread warmed up
                t_full = concurrent_time(lambda: core.run(crops), workers, n_it)
                ms_batch = 1e3 * t_full * workers  # each thread's own batch time
            refiner = [max(t_dec[k] - t_dec[k - 1], 0.0) for k in range(1, len(t_dec))]
            total = t_enc + t_dec[-1]
            rows.append({
                "precision": prec, "compile": compile, "workers": workers, "batch": B, "crops_per_s": B / t_full,
                "ms_per_batch": ms_batch,
                "backbone_share": t_enc / total, "coarse_share": t_dec[0] / total,
                "refiner_shares": [r / total for r in refiner],
            })
    return rows


def format_table(rows: list[dict], title: str = "") -> str:
    n_ref = len(rows[0]["refiner_shares"]) if rows else 0
    head = "| precision | batch | crops/s | ms/batch | backbone | coarse | " + " | ".join(f"refiner {i + 1}" for i in range(n_ref)) + " |"
    sep = "|" + "---|" * (6 + n_ref)
    lines = ([title] if title else []) + [head, sep]
    for r in rows:
        ref = " | ".join(f"{100 * x:.1f}%" for x in r["refiner_shares"])
        lines.append(f"| {r['precision']} | {r['batch']} | {r['crops_per_s']:.1f} | {r['ms_per_batch']:.1f} | "
                     f"{100 * r['backbone_share']:.1f}% | {100 * r['coarse_share']:.1f}% | {ref} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="crt6d bench-model", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 8, 32])
    ap.add_argument("--device", default="auto", help="auto, cpu or cuda")
    ap.add_argument("--precision", nargs="+", default=None, help="fp32 bf16 fp16 (default: per device)")
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=0,
                    help="torch CPU threads (0 = torch default; with --workers N: cores / N)")
    ap.add_argument("--workers", type=int, default=1,
                    help="threads running batches at once, as crt6d serve --model-workers (crops/s is their sum)")
    from crt6d.model.inference import COMPILE_MODES

    ap.add_argument("--compile", default="off", choices=COMPILE_MODES,
                    help="torch.compile the backbone (as crt6d serve --compile); the warm-up calls compile")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    import platform

    import torch

    if args.workers < 1:
        ap.error("--workers must be >= 1")
    if args.workers > 1 and args.compile != "off":
        ap.error("--workers > 1 needs --compile off (as crt6d serve)")
    if args.workers > 1 and not args.threads:
        import os

        args.threads = max(1, len(os.sched_getaffinity(0)) // args.workers)
    if args.threads:
        torch.set_num_threads(args.threads)
    from crt6d.model.inference import resolve_device

    device = resolve_device(args.device).type
    rows = bench(args.preset, args.batch, device, args.precision, args.warmup, args.iters, compile=args.compile,
                 workers=args.workers)
    machine = torch.cuda.get_device_name(0) if device == "cuda" else f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads"
    if args.workers > 1:
        machine += f" x {args.workers} workers"
    if args.json:
        print(json.dumps({"preset": args.preset, "device": device, "machine": machine, "rows": rows}, indent=2))
    else:
        print(format_table(rows, f"crt6d bench-model --preset {args.preset} on {device} ({machine}), torch {torch.__version__}"))
    return 0
