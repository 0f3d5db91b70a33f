"""``crt6d info``: a preset's (or checkpoint's) config, parameter count and GFLOPs per crop."""

from __future__ import annotations

import argparse
import json
import sys


def model_stats(config, objects=None) -> dict:
    """Parameter counts per part and forward GFLOPs for one crop (torch's FLOP counter)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from crt6d.model.network import build_model
    from crt6d.model.objects import cube_object_set

    if objects is None:  # FLOPs do not depend on the object
        objects = cube_object_set(config.n_keypoints)
    model = build_model(config, objects).eval()
    s = config.input_size
    imgs = torch.rand(1, 3, s, s)
    K = torch.tensor([[[572.0, 0, 320], [0, 572, 240], [0, 0, 1]]])
    box = torch.tensor([[320.0, 240.0, 200.0]])
    idx = torch.zeros(1, dtype=torch.long)
    with torch.no_grad():
        with FlopCounterMode(display=False) as fc_all:
            model(imgs, idx, box, K)
        with FlopCounterMode(display=False) as fc_bb:
            model.encode(imgs)
    count = lambda m: sum(p.numel() for p in m.parameters())
    return {
        "parameters": count(model),
        "parameters_backbone": count(model.backbone),
        "parameters_coarse": count(model.coarse),
        "parameters_per_refiner": count(model.refiners[0]) if len(model.refiners) else 0,
        "gflops_per_crop": fc_all.get_total_flops() / 1e9,
        "gflops_backbone": fc_bb.get_total_flops() / 1e9,
        "n_levels": config.n_levels,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="crt6d info", description=__doc__)
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--preset", default="paper", help="preset name (paper, cpu, tiny)")
    src.add_argument("--checkpoint", help="describe a checkpoint instead of a preset")
    ap.add_argument("--json", action="store_true", help="print JSON")
    args = ap.parse_args(argv)
    from crt6d.model.config import get_preset

    objects = None
    meta = {}
    if args.checkpoint:
        from crt6d.model.checkpoint import load_checkpoint

        loaded = load_checkpoint(args.checkpoint)
        config, objects, meta = loaded.config, loaded.objects, loaded.meta
        source = {"checkpoint": args.checkpoint}
    else:
        try:
            config = get_preset(args.preset)
        except KeyError as e:
            print(f"crt6d info: {e.args[0]}", file=sys.stderr)
            return 2
        source = {"preset": args.preset}
    stats = model_stats(config, objects)
    out = {**source, "config": config.model_dump(), **stats}
    if objects is not None:
        out["objects"] = [{"obj_id": i, "name": n, "diameter_mm": float(d)}
                          for i, n, d in zip(objects.obj_ids, objects.names, objects.diameters)]
        out["meta"] = meta
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        c = out["config"]
        shared = ""
        if c.get("share_refiners"):
            shared = " (one shared refiner, queries restarted)" if c.get("restart_query") else " (one shared refiner)"
        print(f"{source}: {c['backbone']} @ {c['input_size']} px, d_model {c['d_model']}, K={c['n_keypoints']}, "
              f"{c['n_refiners']} refinement iterations{shared}, {c['n_heads']} heads x {c['n_points']} points x {c['n_levels']} levels")
        print(f"parameters {out['parameters'] / 1e6:.2f} M (backbone {out['parameters_backbone'] / 1e6:.2f} M); "
              f"{out['gflops_per_crop']:.2f} GFLOPs per crop (backbone {out['gflops_backbone']:.2f})")
    return 0
