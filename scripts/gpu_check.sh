#!/usr/bin/env bash
# The GPU check (docs/lerobot.md): full-size pi0 and SmolVLA action-chunk latency with and without ECHO
# (every variant) at 1e5 memories and peak GPU memory -> benchmarks/results/gpu_check.json. Weights are
# random, built from LeRobot configs of the real sizes: nothing is downloaded at run time.
#
#   bash scripts/gpu_check.sh --prepare wheels/   # on a machine with PyPI: gather the wheels beyond torch
#   bash scripts/gpu_check.sh --wheels wheels/    # on the (offline) GPU machine: install them, run (< 8 min)
#   bash scripts/gpu_check.sh --dry-run           # on a CPU: the same code at tiny size (what the tests run)
#
# The GPU machine needs Python 3.12 with torch 2.11 (CUDA) and transformers; --prepare collects LeRobot
# 0.6.1 [pi,smolvla] and its other needs (torch and its CUDA libraries left out) plus echo-vla's wheel.
# Options: --out FILE (default benchmarks/results/gpu_check.json), --memories N, --python PY
# (default: $GPU_CHECK_PYTHON, else .venv-lerobot/bin/python when present, else python3).
set -euo pipefail
cd "$(dirname "$0")/.."

MODE=gpu WHEELS="" OUT=benchmarks/results/gpu_check.json MEMORIES="" PY=${GPU_CHECK_PYTHON:-}
while (($#)); do
    case "$1" in
        --dry-run) MODE=dry; shift ;;
        --prepare) MODE=prepare; WHEELS=${2:?--prepare needs a folder}; shift 2 ;;
        --wheels) WHEELS=${2:?--wheels needs a folder}; shift 2 ;;
        --out) OUT=${2:?}; shift 2 ;;
        --memories) MEMORIES=${2:?}; shift 2 ;;
        --python) PY=${2:?}; shift 2 ;;
        *) echo "error: unknown option $1 (see the header of $0)" >&2; exit 2 ;;
    esac
done
if [[ -z "$PY" ]]; then
    if [[ -x .venv-lerobot/bin/python ]]; then PY=.venv-lerobot/bin/python; else PY=python3; fi
fi
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 TOKENIZERS_PARALLELISM=false PYTHONUNBUFFERED=1

case "$MODE" in
prepare)
    mkdir -p "$WHEELS"
    echo "== resolving lerobot[pi,smolvla]==0.6.1 + echo-vla for Python 3.12 / torch 2.11"
    "$PY" -m pip install -qq --dry-run --ignore-installed --report "$WHEELS/resolve.json" \
        "torch==2.11.0" "lerobot[pi,smolvla]==0.6.1" .
    "$PY" - "$WHEELS/resolve.json" "$WHEELS/requirements.txt" <<'PYEOF'
import json, re, sys
norm = lambda n: re.sub(r"[-_.]+", "-", n).lower()
# what the GPU machine already has (torch with its CUDA libraries), and echo-vla (built as a wheel below)
have = lambda n: n in {"torch", "triton", "echo-vla"} or n.startswith(("nvidia-", "cuda-"))
pins = sorted(f"{m['name']}=={m['version']}" for m in (i["metadata"] for i in json.load(open(sys.argv[1]))["install"])
              if not have(norm(m["name"])))
open(sys.argv[2], "w").write("\n".join(pins) + "\n")
print(f"   {len(pins)} packages")
PYEOF
    "$PY" -m pip download -q --no-deps -d "$WHEELS" -r "$WHEELS/requirements.txt"
    "$PY" -m pip wheel -q --no-deps -w "$WHEELS" .
    echo "== $(du -sh "$WHEELS" | cut -f1) in $WHEELS; on the GPU machine: bash scripts/gpu_check.sh --wheels $WHEELS"
    ;;
dry)
    "$PY" benchmarks/gpu_check.py --device cpu --size tiny --memories "${MEMORIES:-2000}" --repeats 3 --out "$OUT"
    echo "== dry run written to $OUT"
    ;;
gpu)
    if [[ -n "$WHEELS" ]]; then
        echo "== installing from $WHEELS (offline)"
        "$PY" -m pip install -q --no-index --find-links "$WHEELS" --no-deps -r "$WHEELS/requirements.txt"
        "$PY" -m pip install -q --no-index --find-links "$WHEELS" --no-deps echo-vla
    fi
    "$PY" -c 'import torch, sys; sys.exit(0 if torch.cuda.is_available() else "no CUDA device: use --dry-run on a CPU")'
    timeout 480 "$PY" benchmarks/gpu_check.py --device cuda --size full --memories "${MEMORIES:-100000}" --out "$OUT"
    echo "== written to $OUT"
    ;;
esac
