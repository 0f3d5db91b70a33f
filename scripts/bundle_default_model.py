"""Bundle a trained run as the default model: model/assets/default.safetensors (bf16 weights, <= 50 MB).

    python scripts/bundle_default_model.py RUN/model.safetensors [--note "..."] [--tie-refiners]

The checkpoint keeps its config, object set and verification head (if it has one; add one with
``crt6d train-verifier``); the extra metadata records where it came from.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

LIMIT = 50 * 1024 * 1024


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--out", default=None, help="default: the bundled default path")
    ap.add_argument("--note", default="", help="free text stored in the metadata (e.g. the training command)")
    ap.add_argument("--tie-refiners", action="store_true",
                    help="keep refiner 1 only and run it at every iteration, each from the initial queries "
                         "(share_refiners + restart_query); refiners 2..N are dropped")
    args = ap.parse_args(argv)
    from crt6d.model.checkpoint import default_checkpoint_path, load_checkpoint, save_checkpoint, tie_refiners

    loaded = load_checkpoint(args.checkpoint)
    if args.tie_refiners and not loaded.config.share_refiners:
        loaded = tie_refiners(loaded)
    out = Path(args.out) if args.out else default_checkpoint_path()
    extra = {k: v for k, v in loaded.meta.items() if k != "format"}
    extra.update({"bundled_from": str(args.checkpoint), "note": args.note, "weights_dtype": "bfloat16"})
    # a verification head fitted to this network stays (tie_refiners makes another network and drops it)
    save_checkpoint(out, loaded.model, loaded.config, loaded.objects, extra=extra, half=True, verifier=loaded.verifier)
    size = out.stat().st_size
    print(json.dumps({"out": str(out), "bytes": size, "objects": loaded.objects.obj_ids, **extra}, indent=2))
    if size > LIMIT:
        print(f"{out} is {size} bytes, over the 50 MB limit", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
