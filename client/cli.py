"""The ``crt6d`` console script.

Subcommands are looked up in :data:`COMMANDS` and imported only when run, so ``crt6d --help`` and the
client commands work from the base install (no torch). Each target module exposes ``main(argv) -> int``.
"""

from __future__ import annotations

import importlib
import sys

# name -> (module, one-line help). Modules are imported lazily.
COMMANDS: dict[str, tuple[str, str]] = {
    "info": ("crt6d.model.info", "print a preset's config, parameter count and GFLOPs per crop"),
    "bench-model": ("crt6d.model.bench", "benchmark the network offline (crops/s, stage shares)"),
    "synth": ("crt6d.model.data.synth", "render a synthetic BOP-format dataset"),
    "synth-stats": ("crt6d.model.data.stats", "appearance statistics of object crops (renders vs photos)"),
    "show": ("crt6d.model.data.show", "draw ground-truth boxes, axes and keypoints over an image"),
    "train": ("crt6d.model.train.loop", "train a CRT-6D model"),
    "train-verifier": ("crt6d.model.train_verifier", "fit and calibrate a checkpoint's verification head (confidence)"),
    "eval": ("crt6d.model.eval.run", "evaluate a checkpoint on a BOP dataset, per refinement iteration"),
    "score": ("crt6d.model.eval.score", "BOP'19 scores (AR, AR_MSSD, AR_MSPD, AR_VSD) of any BOP results CSV"),
    "serve": ("crt6d.service.main", "run the pose service (REST + gRPC)"),
    "predict": ("crt6d.client.predict", "send one image to a running server and draw the poses"),
    "stream": ("crt6d.client.stream", "stream frames to a running server over gRPC"),
}


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: crt6d COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "run 'crt6d COMMAND --help' for a command's options"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] in ("-V", "--version"):
        from importlib.metadata import version

        print(version("crt6d"))
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"crt6d: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
