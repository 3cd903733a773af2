#!/usr/bin/env bash
# One-GPU check, under 8 minutes: writes one JSON file with paper-size steps/s for every policy's
# every stage in fp32 and bf16 (side by side), a DDP run of the quickstart on the GPU(s), the
# streaming step latency on the GPU, and peak memory.
#
#   bash benchmarks/gpu_check.sh [--dry-run] [OUT.json]      (default OUT: gpu_check.json)
#
# --dry-run (or N2N_GPU_CHECK_DRY=1): tiny sizes on the CPU (bf16 through CPU autocast), so the
# tests check the script and the JSON's keys without a GPU. PYTHON picks the interpreter (default:
# python); N2N_GPU_CHECK_DEVICES the DDP run's GPU count (default 1).
# Each part has its own time limit; one that fails or runs out is recorded under "errors" (the
# rows measured before it stopped are kept), the JSON is still written, and the exit code is 1.
set -euo pipefail

DRY="${N2N_GPU_CHECK_DRY:-0}"
if [[ "${1:-}" == "--dry-run" ]]; then DRY=1; shift; fi
OUT="${1:-gpu_check.json}"
PY="${PYTHON:-python}"
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export HF_HUB_OFFLINE=1 WANDB_MODE=offline PYTHONPATH="$HERE${PYTHONPATH:+:$PYTHONPATH}"
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT
: > "$TMP/errors"
# the CLI as a command `timeout` can run; `-m`, so Lightning's DDP launcher can re-run it per rank
N2N=("$PY" -m n2n.cli)
# part NAME SECONDS CMD...: run CMD under a time limit; a failure is noted, not fatal
part() {
    local name="$1" limit="$2"; shift 2
    local rc=0
    timeout "$limit" "$@" || rc=$?
    if [[ $rc -ne 0 ]]; then
        if [[ $rc -eq 124 ]]; then echo "$name: ran past its ${limit} s" >> "$TMP/errors"
        else echo "$name: exit code $rc" >> "$TMP/errors"; fi
    fi
}

if [[ "$DRY" == "1" ]]; then
    part train 240 "$PY" "$HERE/benchmarks/bench_train.py" --sizes quickstart --batches 1 --batch 4 --threads 1 \
        --options bf16-mixed --json "$TMP/train.json" 2>/dev/null
    part streaming 60 "${N2N[@]}" bench --policies narrate2nav --image-size 32 32 --steps 2 --threads 1 --json > "$TMP/stream.json"
    echo '{"ran": false, "why": "dry run: no GPU"}' > "$TMP/ddp.json"
    DEVICE=cpu
else
    "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'gpu_check: no CUDA device visible; use --dry-run')"
    part train 270 "$PY" "$HERE/benchmarks/bench_train.py" --sizes paper --batches 5 --paper-batch 16 --device cuda \
        --options bf16-mixed --json "$TMP/train.json"
    GPUS="${N2N_GPU_CHECK_DEVICES:-1}"
    start=$(date +%s)
    ok=true
    timeout 100 "${N2N[@]}" run "$HERE/experiments/quickstart.yaml" trainer.accelerator=gpu "trainer.devices=$GPUS" \
        trainer.strategy=ddp teacher.epochs=1 pretrain.epochs=1 finetune.epochs=1 --out "$TMP/runs" --force \
        > "$TMP/ddp.log" 2>&1 || { ok=false; echo "ddp_quickstart: failed (see its log_tail)" >> "$TMP/errors"; }
    echo "{\"ran\": true, \"ok\": $ok, \"devices\": $GPUS, \"seconds\": $(( $(date +%s) - start )), \"log_tail\": $("$PY" -c \
        "import json,sys; print(json.dumps(open(sys.argv[1]).read()[-600:]))" "$TMP/ddp.log")}" > "$TMP/ddp.json"
    part streaming 70 "${N2N[@]}" bench --sizes paper,paper96 --device cuda --steps 50 --json > "$TMP/stream.json"
    DEVICE=cuda
fi

"$PY" - "$TMP" "$OUT" "$DEVICE" "$DRY" <<'PYEOF'
import json, sys
from pathlib import Path
from n2n.io import atomic_write_json
tmp, out, device, dry = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], sys.argv[4] == "1"
errors = [e for e in (tmp / "errors").read_text().splitlines() if e]

def part(name, empty):
    try:
        return json.loads((tmp / name).read_text())
    except (OSError, ValueError):
        return empty

train = part("train.json", {"rows": []})
stream = part("stream.json", None)
if stream is None and not any(e.startswith("streaming") for e in errors):
    errors.append("streaming: wrote no JSON")
# bench_train's labels: "default" is fp32 (the framework's default precision), "bf16-mixed" is bf16
label = {"default": "fp32", "bf16-mixed": "bf16"}
rows = [{k: r[k] for k in ("size", "policy", "stage", "cache")}
        | {label.get(name, name): {"steps_per_s": 1.0 / v["step_s"], **v} for name, v in r.items() if isinstance(v, dict)}
        for r in train["rows"]]
peaks = [v["peak_mem_mb"] for r in rows for v in r.values() if isinstance(v, dict) and v.get("peak_mem_mb")]
gpu = None
if device == "cuda":
    import torch
    gpu = torch.cuda.get_device_name()
atomic_write_json(out, {"dry_run": dry, "device": device, "gpu": gpu, "errors": errors,
                        "train_steps_per_s": rows, "ddp_quickstart": part("ddp.json", None),
                        "streaming": stream, "peak_mem_mb": {"train_max": max(peaks) if peaks else None}})
print(f"gpu_check: wrote {out}" + (f" ({len(errors)} part(s) failed: {'; '.join(errors)})" if errors else ""))
sys.exit(1 if errors else 0)
PYEOF
