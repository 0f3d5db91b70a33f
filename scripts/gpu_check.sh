#!/usr/bin/env bash
# GPU check of the served model, one report: offline throughput (`crt6d bench-model --device cuda`, the
# paper and the served preset, fp16 and bf16, batch 1-64) and the served benchmark (scripts/bench_serve.py
# at 1/16/64 clients, REST and gRPC), written as one JSON and one Markdown file. Sized to finish in under
# 6 minutes on one GPU.
#
#   scripts/gpu_check.sh [--out DIR] [--dry-run]
#
# Run it from the repository with its virtualenv active (or VENV=path). --dry-run, or a machine without
# CUDA, runs the same steps on the CPU with tiny settings (the CI test does that).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT_DIR="${OUT:-$ROOT/gpu-check}"
DRY=0
while [[ $# -gt 0 ]]; do
  case "$1" in
    --out) OUT_DIR="$2"; shift 2 ;;
    --dry-run) DRY=1; shift ;;
    -h|--help) sed -n 2,11p "$0"; exit 0 ;;
    *) echo "unknown argument $1" >&2; exit 2 ;;
  esac
done
if [[ -n "${VENV:-}" ]]; then . "$VENV/bin/activate"; fi
PY="${PYTHON:-python}"
mkdir -p "$OUT_DIR"
cd "$ROOT"

if [[ $DRY -eq 0 ]] && ! "$PY" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)'; then
  echo "gpu_check: no CUDA device: running the dry run on the CPU" >&2
  DRY=1
fi
SERVED_PRESET="${SERVED_PRESET:-cpu}"
if [[ $DRY -eq 1 ]]; then
  DEVICE=cpu; PRESETS=(cpu); PRECISIONS=(fp32); BATCHES=(1); ITERS=1; WARM=0
  SERVE_ARGS=(--concurrency 1 --duration 0.3 --detections 1 --modes on --threads 1 --overload-clients 4 --stream-frames 4)
else
  DEVICE=cuda; PRESETS=(paper "$SERVED_PRESET"); PRECISIONS=(fp16 bf16); BATCHES=(1 2 4 8 16 32 64); ITERS=10; WARM=3
  SERVE_ARGS=(--device cuda --concurrency 1 16 64 --duration 8 --preset "$SERVED_PRESET" --stream-frames 1000)
fi

t0=$(date +%s)
for preset in $(printf '%s\n' "${PRESETS[@]}" | sort -u); do
  echo "== bench-model --device $DEVICE --preset $preset" >&2
  crt6d bench-model --device "$DEVICE" --preset "$preset" --precision "${PRECISIONS[@]}" --batch "${BATCHES[@]}" \
    --iters "$ITERS" --warmup "$WARM" --json > "$OUT_DIR/bench_model_$preset.json"
done
if [[ $DRY -eq 0 ]]; then  # the served preset with CUDA graphs (torch.compile reduce-overhead) on the backbone
  echo "== bench-model --device cuda --preset $SERVED_PRESET --compile reduce-overhead" >&2
  crt6d bench-model --device cuda --preset "$SERVED_PRESET" --precision bf16 --batch 1 16 --iters "$ITERS" \
    --warmup "$WARM" --compile reduce-overhead --json > "$OUT_DIR/bench_model_${SERVED_PRESET}_graphs.json" \
    || echo "gpu_check: the compiled run failed (see above); the report goes on without it" >&2
fi
echo "== bench_serve ${SERVE_ARGS[*]}" >&2
"$PY" scripts/bench_serve.py "${SERVE_ARGS[@]}" --json "$OUT_DIR/bench_serve.json" > "$OUT_DIR/bench_serve.md"

"$PY" - "$OUT_DIR" "$DEVICE" "$DRY" "$t0" <<'EOF'
import json, pathlib, platform, sys, time
out, device, dry, t0 = pathlib.Path(sys.argv[1]), sys.argv[2], sys.argv[3] == "1", int(sys.argv[4])
report = {"device": device, "dry_run": dry, "host": platform.node(), "seconds": round(time.time() - t0, 1),
          "bench_model": {}, "bench_serve": None}
try:
    import torch
    report["gpu"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
except Exception:
    report["gpu"] = None
for p in sorted(out.glob("bench_model_*.json")):
    text = p.read_text()
    try:
        report["bench_model"][p.stem[len("bench_model_"):]] = json.loads(text)
    except ValueError:
        report["bench_model"][p.stem[len("bench_model_"):]] = text
serve = out / "bench_serve.json"
report["bench_serve"] = json.loads(serve.read_text()) if serve.exists() else None
(out / "report.json").write_text(json.dumps(report, indent=1))
md = [f"# GPU check ({'dry run, CPU' if dry else device}; {report['gpu'] or platform.processor() or 'cpu'})",
      "", f"{report['seconds']} s", "", "## bench-model", ""]
for preset, rows in report["bench_model"].items():
    md += [f"### {preset}", "", "```", json.dumps(rows, indent=1)[:20000], "```", ""]
md += ["## served (scripts/bench_serve.py)", "", (out / "bench_serve.md").read_text()]
(out / "report.md").write_text("\n".join(md))
print(out / "report.json")
EOF
