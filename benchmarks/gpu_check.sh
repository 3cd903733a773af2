#!/usr/bin/env bash
# One-GPU check, under 8 minutes: writes one JSON file with paper-size steps/s for each stage in
# bf16 (against fp32, side by side), a one-GPU DDP sanity run of the quickstart, the streaming
# step latency on the GPU, and peak memory.
#
#   bash benchmarks/gpu_check.sh [--dry-run] [OUT.json]      (default OUT: gpu_check.json)
#
# --dry-run (or N2N_GPU_CHECK_DRY=1): tiny sizes on the CPU in seconds, so CI checks the script
# and the JSON's keys without a GPU. PYTHON picks the interpreter (default: python).
set -euo pipefail

DRY="${N2N_GPU_CHECK_DRY:-0}"
if [[ "${1:-}" == "--dry-run" ]]; then DRY=1; shift; fi
OUT="${1:-gpu_check.json}"
PY="${PYTHON:-python}"
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export HF_HUB_OFFLINE=1 WANDB_MODE=offline PYTHONPATH="$HERE${PYTHONPATH:+:$PYTHONPATH}"
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT
n2n() { "$PY" -c "from n2n.cli import main; raise SystemExit(main())" "$@"; }

if [[ "$DRY" == "1" ]]; then
    "$PY" "$HERE/benchmarks/bench_train.py" --sizes quickstart --stages finetune,gnm --batches 1 --threads 1 \
        --json "$TMP/train.json" 2>/dev/null
    n2n bench --policies narrate2nav --image-size 32 32 --steps 2 --threads 1 --json > "$TMP/stream.json"
    echo '{"ran": false, "why": "dry run: no GPU"}' > "$TMP/ddp.json"
    DEVICE=cpu
else
    "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'gpu_check: no CUDA device visible; use --dry-run')"
    timeout 330 "$PY" "$HERE/benchmarks/bench_train.py" --sizes paper --batches 5 --paper-batch 16 --device cuda \
        --options bf16-mixed --json "$TMP/train.json"
    start=$(date +%s)
    if timeout 120 n2n run "$HERE/experiments/quickstart.yaml" trainer.accelerator=gpu trainer.devices=1 \
            trainer.strategy=ddp teacher.epochs=1 pretrain.epochs=1 finetune.epochs=1 --out "$TMP/runs" --force \
            > "$TMP/ddp.log" 2>&1; then ok=true; else ok=false; fi
    echo "{\"ran\": true, \"ok\": $ok, \"seconds\": $(( $(date +%s) - start )), \"log_tail\": $("$PY" -c \
        "import json,sys; print(json.dumps(open(sys.argv[1]).read()[-600:]))" "$TMP/ddp.log")}" > "$TMP/ddp.json"
    timeout 120 n2n bench --sizes paper,paper96 --device cuda --steps 50 --json > "$TMP/stream.json"
    DEVICE=cuda
fi

"$PY" - "$TMP" "$OUT" "$DEVICE" "$DRY" <<'PYEOF'
import json, sys
from pathlib import Path
from n2n.io import atomic_write_json
tmp, out, device, dry = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], sys.argv[4] == "1"
train = json.loads((tmp / "train.json").read_text())
stream = json.loads((tmp / "stream.json").read_text())
peaks = [v["peak_mem_mb"] for r in train["rows"] for v in r.values() if isinstance(v, dict) and v.get("peak_mem_mb")]
gpu = None
if device == "cuda":
    import torch
    gpu = torch.cuda.get_device_name()
atomic_write_json(out, {"dry_run": dry, "device": device, "gpu": gpu,
                        "train_steps_per_s": [{k: r[k] for k in ("size", "policy", "stage", "cache")}
                                              | {label: {"steps_per_s": 1.0 / v["step_s"], **v}
                                                 for label, v in r.items() if isinstance(v, dict)} for r in train["rows"]],
                        "ddp_quickstart": json.loads((tmp / "ddp.json").read_text()),
                        "streaming": stream, "peak_mem_mb": {"train_max": max(peaks) if peaks else None}})
print(f"gpu_check: wrote {out}")
PYEOF
