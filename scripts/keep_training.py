"""Keep a training run going on fresh renders, and score it on the real photos as it goes.

    python scripts/keep_training.py --run runs/stream --init model/assets/default.safetensors \\
        --models ../shared/lmo/models --backgrounds data/backgrounds --lmo ../shared/lmo \\
        --leg-steps 1500 --score-every 60 -- \\
        --optim adamw --lr 1e-4 --lambda-schedule constant --refine-from-gt 0.7 --perturb 6 0.02 0.04 \\
        --perturb-min-scale 0.15 --gamma-weights 1 1 5 --batch 16 --amp off --workers 1 --threads 2

The run is a chain of legs. Leg k trains ``--leg-steps`` steps (``crt6d train``, the options after
``--``) on render set k, starting from leg k-1's weights (leg 0 from ``--init``) with a fresh optimiser,
in ``RUN/legK``. Render set k is ``RUN/renders/setK`` (``crt6d synth``, ``--scenes`` x
``--images-per-scene`` upright-biased renders, seed ``--seed-base`` + k; ``--first-set DIR`` uses an
existing set as set 0); while leg k trains, set k+1 renders beside it, so every leg sees renders that no
earlier leg saw. Both run under ``nice``.

Every ``--score-every`` minutes, and at the end of every leg, the newest checkpoint is scored with
``crt6d eval`` on real-dev + real-val (ground-truth boxes), and one row goes into ``RUN/scores.jsonl``
and the table ``RUN/scores.md``: ADD(-S)@0.1d per iteration on the pooled targets, AR_MSPD at the last
iteration, the hold from the truth, and the paired comparison with ``--init`` at the last iteration
(targets only the checkpoint gets, only ``--init`` gets, exact McNemar p), all in percent but p. The photos are validation
only: nothing here trains on them or picks anything per image from them.

Running the same command again continues: a finished leg (its ``state.pt`` at ``--leg-steps``) is
skipped, an unfinished one resumes (``crt6d train --resume``), a render set marked complete is reused
and a half-written one is rendered again. ``--legs N`` stops after leg N-1 (default: no end).
``--dry-run`` prints what the next leg would run and exits. Ctrl-C (or SIGTERM) stops the children;
run the command again to go on.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

SPLITS = ("real-dev", "real-val")
DONE = ".complete"  # marker written into a render set once crt6d synth has finished it


# ------------------------------------------------------------------------------------------- plan
def parse_args(argv: list[str]) -> argparse.Namespace:
    if "--" in argv:
        i = argv.index("--")
        own, train_extra = argv[:i], argv[i + 1:]
    else:
        own, train_extra = argv, []
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, required=True, help="run folder (legs, render sets, scores)")
    ap.add_argument("--init", type=Path, required=True, help="checkpoint leg 0 starts from, and the one scored against")
    ap.add_argument("--models", type=Path, required=True, help="BOP models folder of the objects (renders and training)")
    ap.add_argument("--backgrounds", type=Path, default=None, help="real photographs for backgrounds (synth and train)")
    ap.add_argument("--lmo", type=Path, default=None, help="LM-O root with real-dev/ and real-val/ (no scoring without it)")
    ap.add_argument("--leg-steps", type=int, default=1500, help="training steps per leg")
    ap.add_argument("--legs", type=int, default=0, help="stop after this many legs (0: no end)")
    ap.add_argument("--score-every", type=float, default=60.0, help="minutes between scorings during a leg (0: only at leg ends)")
    ap.add_argument("--scenes", type=int, default=100, help="scenes per render set")
    ap.add_argument("--images-per-scene", type=int, default=8)
    ap.add_argument("--upright-fraction", type=float, default=0.7)
    ap.add_argument("--seed-base", type=int, default=31000, help="render set k uses seed SEED_BASE + k")
    ap.add_argument("--first-set", type=Path, default=None, help="an existing render set to train leg 0 on")
    ap.add_argument("--first-leg-args", default="", metavar="ARGS",
                    help="crt6d train options for leg 0 only, when it starts from --init (one string, e.g. "
                         "'--override {\"input_size\": 256} --reinit coarse.fc1' to change the crop)")
    ap.add_argument("--nice", type=int, default=19, help="niceness of the renders, the training and the scoring")
    ap.add_argument("--crt6d", default=None, help="the crt6d command (default: this interpreter's crt6d)")
    ap.add_argument("--dry-run", action="store_true", help="print the next leg's commands and exit")
    args = ap.parse_args(own)
    if args.leg_steps < 1:
        ap.error(f"--leg-steps must be >= 1, got {args.leg_steps}")
    if args.legs < 0:
        ap.error(f"--legs must be >= 0, got {args.legs}")
    if args.score_every < 0:
        ap.error(f"--score-every must be >= 0 minutes, got {args.score_every}")
    for bad in ("--data", "--out", "--init", "--resume", "--iters", "--models", "--backgrounds"):
        if bad in train_extra:
            ap.error(f"{bad} after '--' is set by keep_training itself (legs, render sets, --leg-steps)")
    args.train_extra = train_extra
    return args


def crt6d_cmd(args) -> list[str]:
    if args.crt6d:
        return [args.crt6d]
    exe = Path(sys.executable).with_name("crt6d")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "crt6d.client.cli"]


def niced(args, cmd: list[str]) -> list[str]:
    return (["nice", "-n", str(args.nice)] if args.nice and shutil.which("nice") else []) + cmd


def set_dir(args, k: int) -> Path:
    if k == 0 and args.first_set is not None:
        return args.first_set
    return args.run / "renders" / f"set{k}"


def leg_dir(args, k: int) -> Path:
    return args.run / f"leg{k}"


def set_complete(args, k: int) -> bool:
    d = set_dir(args, k)
    if k == 0 and args.first_set is not None:
        return d.is_dir()
    return (d / DONE).is_file()


def render_cmd(args, k: int) -> list[str]:
    cmd = crt6d_cmd(args) + ["synth", "--models", str(args.models), "--out", str(set_dir(args, k)),
                             "--scenes", str(args.scenes), "--images-per-scene", str(args.images_per_scene),
                             "--seed", str(args.seed_base + k), "--workers", "1", "--rgb-format", "jpg",
                             "--upright-fraction", str(args.upright_fraction)]
    if args.backgrounds is not None:
        cmd += ["--backgrounds", str(args.backgrounds)]
    return niced(args, cmd)


def leg_step(path: Path) -> int | None:
    """The step a leg's ``state.pt`` reached, None without one."""
    state = path / "state.pt"
    if not state.is_file():
        return None
    import torch

    return int(torch.load(state, map_location="cpu", weights_only=True)["step"])


def train_cmd(args, k: int) -> list[str]:
    """Leg k's crt6d train: resumes its own state.pt, else starts from leg k-1's weights (leg 0: --init)."""
    out = leg_dir(args, k)
    cmd = crt6d_cmd(args) + ["train", "--data", str(set_dir(args, k)), "--models", str(args.models),
                             "--out", str(out), "--iters", str(args.leg_steps)]
    if args.backgrounds is not None:
        cmd += ["--backgrounds", str(args.backgrounds)]
    if (out / "state.pt").is_file():
        cmd += ["--resume"]
    elif k == 0:
        cmd += ["--init", str(args.init)] + shlex.split(args.first_leg_args)
    else:
        cmd += ["--init", str(leg_dir(args, k - 1) / "model.safetensors")]
    return niced(args, cmd + list(args.train_extra))


def first_open_leg(args) -> int:
    k = 0
    while (leg_step(leg_dir(args, k)) or 0) >= args.leg_steps:
        k += 1
    return k


# ------------------------------------------------------------------------------------------- scoring
def pooled_row(summaries: dict[str, dict], comparisons: dict[str, dict]) -> dict:
    """One scores row from each split's ``crt6d eval`` summary and paired comparison (``crt6d score
    --against``'s ``comparison``): percentages over the pooled targets."""
    from crt6d.model.eval.significance import mcnemar_exact

    its = sorted(next(iter(summaries.values()))["iterations"], key=int)
    n = sum(s["iterations"][its[-1]]["overall"]["n"] for s in summaries.values())

    def pool(get) -> float:
        return round(sum(get(s) * s["iterations"][its[-1]]["overall"]["n"] for s in summaries.values()) / n, 2)

    row = {"targets": n,
           "add01": [pool(lambda s, i=i: s["iterations"][i]["overall"]["add_s_0.1d"]) for i in its],
           "ar_mspd": pool(lambda s: s["iterations"][its[-1]]["overall"]["ar_mspd"])}
    if all(s.get("hold_from_truth") for s in summaries.values()):
        row["hold"] = [pool(lambda s, i=i: s["hold_from_truth"]["iterations"][i]["add_s_0.1d"]) for i in its]
    if comparisons:
        only_new = sum(c["only_a"] for c in comparisons.values())
        only_init = sum(c["only_b"] for c in comparisons.values())
        row.update(only_new=only_new, only_init=only_init, p=round(mcnemar_exact(only_new, only_init), 6))
    return row


def scorable(args) -> bool:
    """--lmo is given and has both splits."""
    return args.lmo is not None and all((args.lmo / s).is_dir() for s in SPLITS)


def score_checkpoint(args, ckpt: Path, tag: str, log=print) -> dict:
    """Scores ``ckpt`` on real-dev + real-val (needs :func:`scorable`)."""
    from crt6d.model.eval.score import score_results

    out = args.run / "scores" / tag
    out.mkdir(parents=True, exist_ok=True)
    base = args.run / "scores" / "init"
    summaries, comparisons = {}, {}
    for split in SPLITS:
        name = f"crt6d_lmo-{split.replace('-', '')}.csv"
        for d, c, extra in ((base, args.init, ["--no-hold"]), (out, ckpt, [])):
            if d == base and (d / name).is_file():  # --init is scored once per run
                continue
            d.mkdir(parents=True, exist_ok=True)
            cmd = niced(args, crt6d_cmd(args) + ["eval", "--checkpoint", str(c), "--data", str(args.lmo),
                                                 "--split", split, "--out", str(d / name), "--summary",
                                                 str(d / f"{split}.json"), "--no-vsd", "--no-progress"] + extra)
            log(f"keep_training: scoring {c} on {split}")
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        summaries[split] = json.loads((out / f"{split}.json").read_text())
        comparisons[split] = score_results(args.lmo, split, out / name, against=base / name)["comparison"]
    return pooled_row(summaries, comparisons)


def write_scores(run: Path, row: dict) -> None:
    with open(run / "scores.jsonl", "a") as f:
        f.write(json.dumps(row) + "\n")
    rows = [json.loads(x) for x in (run / "scores.jsonl").read_text().splitlines() if x.strip()]
    lines = ["# Scores on real-dev + real-val (ground-truth boxes)", "",
             "| time (UTC) | leg | step | targets | ADD(-S)@0.1d per iteration | AR_MSPD, last iteration | hold from the truth | "
             "only this / only --init, McNemar p |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        hold = " / ".join(f"{v:.1f}" for v in r.get("hold", [])) or "-"
        cmp = f"{r['only_new']} / {r['only_init']}, p {r['p']:.3g}" if "p" in r else "-"
        lines.append(f"| {r['time']} | {r['leg']} | {r['step']} | {r['targets']} | "
                     f"{' / '.join(f'{v:.1f}' for v in r['add01'])} | {r['ar_mspd']:.1f} | {hold} | {cmp} |")
    (run / "scores.md").write_text("\n".join(lines) + "\n")


# ------------------------------------------------------------------------------------------- loop
class Children:
    """The running renders and training; stopped together on exit."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def start(self, cmd: list[str], log: Path) -> subprocess.Popen:
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "ab") as f:
            p = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
        self.procs.append(p)
        return p

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)


def render(args, k: int, children: Children) -> subprocess.Popen | None:
    """Starts render set k unless it is complete (a half-written one is removed first)."""
    if set_complete(args, k):
        return None
    d = set_dir(args, k)
    if d.exists():
        shutil.rmtree(d)
    return children.start(render_cmd(args, k), args.run / "logs" / f"set{k}.log")


def mark_rendered(args, k: int, proc: subprocess.Popen | None) -> None:
    if proc is None:
        return
    if proc.wait() != 0:
        raise SystemExit(f"keep_training: rendering set {k} failed (see {args.run / 'logs' / f'set{k}.log'})")
    (set_dir(args, k) / DONE).write_text(dt.datetime.now(dt.timezone.utc).isoformat() + "\n")


def run(args, log=print) -> int:
    args.run.mkdir(parents=True, exist_ok=True)
    k = first_open_leg(args)
    if args.legs and k >= args.legs:
        log(f"keep_training: all {args.legs} legs are done ({args.run})")
        return 0
    if args.dry_run:
        if not set_complete(args, k):
            print(" ".join(render_cmd(args, k)))
        print(" ".join(train_cmd(args, k)))
        print(" ".join(render_cmd(args, k + 1)))
        return 0
    children = Children()

    def on_signal(signum, frame):  # noqa: ARG001
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_signal)
    try:
        mark_rendered(args, k, render(args, k, children))
        while not args.legs or k < args.legs:
            nxt = render(args, k + 1, children)
            log(f"keep_training: leg {k} on {set_dir(args, k)} ({args.leg_steps} steps)")
            trainer = children.start(train_cmd(args, k), args.run / "logs" / f"leg{k}.log")
            last_score = time.monotonic()
            while trainer.poll() is None:
                time.sleep(10)
                if nxt is not None and nxt.poll() is not None:  # mark the next set as soon as it is written
                    mark_rendered(args, k + 1, nxt)
                    nxt = None
                ckpt = leg_dir(args, k) / "model.safetensors"
                if args.score_every and time.monotonic() - last_score > 60 * args.score_every and ckpt.is_file():
                    score_and_log(args, k, ckpt, log)
                    last_score = time.monotonic()
            if trainer.returncode != 0:
                raise SystemExit(f"keep_training: leg {k} failed (see {args.run / 'logs' / f'leg{k}.log'})")
            score_and_log(args, k, leg_dir(args, k) / "model.safetensors", log)
            mark_rendered(args, k + 1, nxt)
            k += 1
    except KeyboardInterrupt:
        log("keep_training: stopped; run the same command again to go on")
        return 130
    finally:
        children.stop()
    return 0


def score_and_log(args, k: int, ckpt: Path, log=print) -> None:
    if not scorable(args):
        log("keep_training: no --lmo real-dev/real-val: not scored")
        return
    step = leg_step(leg_dir(args, k))
    tag = f"leg{k}_step{step}"
    snap = args.run / "scores" / tag / "model.safetensors"  # scored as it was: the leg goes on writing its own
    snap.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(ckpt, snap)
    row = score_checkpoint(args, snap, tag, log)
    row = {"time": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M"), "leg": k, "step": step, **row}
    write_scores(args.run, row)
    log(f"keep_training: leg {k} step {step}: ADD(-S)@0.1d {row['add01']} (real-dev + real-val, {row['targets']} targets)")


def main(argv: list[str] | None = None) -> int:
    return run(parse_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    sys.exit(main())
