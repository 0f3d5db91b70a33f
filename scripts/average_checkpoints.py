"""Average the weights of several checkpoints of one run (uniform, SWA style) into one checkpoint.

    python scripts/average_checkpoints.py RUN/ckpts/step_750.safetensors ... --out avg.safetensors

Meant for the stage-4 refit (README "Training and evaluation"): its backbone and coarse head are frozen,
so the checkpoints differ only in the refiners, and the average smooths the step-to-step noise of the
later refiners. The checkpoints must share config and object set. BatchNorm statistics are averaged like
every other float tensor; that is only exact when they are equal (frozen), so a difference is reported.
Integer buffers (BatchNorm's batch counter) are taken from the first checkpoint.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def average(paths: list[str | Path]):
    """(Loaded of the first checkpoint with the averaged weights, max |difference| of BatchNorm stats)."""
    from crt6d.model.checkpoint import load_checkpoint

    if not paths:
        raise ValueError("no checkpoints to average")
    first = load_checkpoint(paths[0])
    ref_cfg, ref_obj = first.config.model_dump(), first.objects.obj_ids
    ref = first.model.state_dict()
    acc = {k: v.double().clone() if v.is_floating_point() else v for k, v in ref.items()}
    bn_diff = 0.0
    for p in paths[1:]:
        other = load_checkpoint(p)
        if other.config.model_dump() != ref_cfg:
            raise ValueError(f"{p}: model config differs from {paths[0]}'s")
        if other.objects.obj_ids != ref_obj:
            raise ValueError(f"{p}: object set {other.objects.obj_ids} differs from {ref_obj}")
        for k, v in other.model.state_dict().items():
            if not v.is_floating_point():
                continue
            if k.endswith(("running_mean", "running_var")):
                bn_diff = max(bn_diff, float((v.double() - ref[k].double()).abs().max()))
            acc[k] += v.double()
    n = len(paths)
    state = {k: (v / n).float() if v.is_floating_point() else v for k, v in acc.items()}
    first.model.load_state_dict(state, strict=True)
    return first, bn_diff


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    from crt6d.model.checkpoint import save_checkpoint

    try:
        loaded, bn_diff = average(args.checkpoints)
    except (ValueError, FileNotFoundError) as e:
        print(f"average_checkpoints: {e}", file=sys.stderr)
        return 2
    extra = {k: v for k, v in loaded.meta.items() if k != "format"}
    extra["averaged_from"] = [str(p) for p in args.checkpoints]
    save_checkpoint(args.out, loaded.model, loaded.config, loaded.objects, extra=extra)
    if bn_diff > 0:
        print(f"average_checkpoints: BatchNorm statistics differ by up to {bn_diff:.3g} between the "
              "checkpoints (not frozen?); their average is only an approximation", file=sys.stderr)
    print(json.dumps({"out": args.out, "averaged_from": extra["averaged_from"]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
