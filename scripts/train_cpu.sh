#!/usr/bin/env bash
# Long, resumable CPU training of the embedded model (refiner and coarse side by side, one thread each),
# in chunks; after each chunk both runs are scored on held-out synthetic objects (RUN/holdout.csv and
# RUN/holdout_curves.png). Stop it at any time: the same command resumes from the last checkpoint.
#
#   bash scripts/train_cpu.sh DATASET RUNS [TOTAL_MINUTES=180] [CHUNK_MINUTES=15]
#
# DATASET: a `megapose-train data` folder with train_synt and holdout_synt splits. TOTAL_MINUTES is the
# length of each run (its learning-rate schedule and iteration ramp follow it, over all sessions).
# Stop rule: when the refiner has trained TOTAL_MINUTES and its held-out rotation error after 5
# iterations is not below 80 % of the starting perturbation, the run has not left its plateau.
# CPU recipe: the refiner trains 1 render-and-compare iteration per sample (REFINER_ITERATIONS), 2.7x
# the samples of the official 3 on these cores; the GPU script keeps the official 3 and their ramp.
# Its x-y outputs train at 20x scale (VXVY_SCALE; crop-pixel shifts of ~5-10 px are then reachable from
# the identity head's small weights; the scale is folded into the saved weights, which stay official).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DATA="${1:?usage: train_cpu.sh DATASET RUNS [TOTAL_MINUTES] [CHUNK_MINUTES]}"
RUNS="${2:?usage: train_cpu.sh DATASET RUNS [TOTAL_MINUTES] [CHUNK_MINUTES]}"
TOTAL="${3:-180}"
CHUNK="${4:-15}"
REFINER_ITERATIONS="${REFINER_ITERATIONS:-1}"
REFINER_TOTAL="${REFINER_TOTAL:-$TOTAL}"   # the refiner's own length (minutes), when it differs
VXVY_SCALE="${VXVY_SCALE:-20}"             # training-time scale of the x-y outputs (folded into checkpoints)
if [ -z "${MEGAPOSE_NO_ENV:-}" ]; then source "$ROOT/scripts/env.sh"; fi
PY="${PYTHON:-python}"
mkdir -p "$RUNS"
COMMON=(--data "$DATA" --backbone resnet18_width=0.25 --render-size 120 160
        --session-minutes "$CHUNK" --threads 1 --save-every-minutes 5 --no-tensorboard)

elapsed_min() {  # minutes trained by a run so far (0 before its first checkpoint)
  "$PY" - "$1" <<'EOF'
import sys, pathlib, torch
p = pathlib.Path(sys.argv[1]) / "training_state.pth.tar"
print(round(torch.load(p, map_location="cpu", weights_only=True)["elapsed_s"] / 60, 2) if p.is_file() else 0)
EOF
}

while :; do
  r=$(elapsed_min "$RUNS/refiner"); c=$(elapsed_min "$RUNS/coarse")
  echo "[train_cpu] $(date -u +%H:%M:%S) refiner ${r} of ${REFINER_TOTAL} min, coarse ${c} of ${TOTAL} min" >&2
  if awk -v r="$r" -v c="$c" -v t="$TOTAL" -v rt="$REFINER_TOTAL" \
      'BEGIN { exit !(r >= rt - 0.05 && c >= t - 0.05) }'; then break; fi
  "$PY" -m megapose_core.cli.train refiner "${COMMON[@]}" --run-dir "$RUNS/refiner" --batch-size 16 \
      --max-minutes "$REFINER_TOTAL" --n-iterations "$REFINER_ITERATIONS" --vxvy-scale "$VXVY_SCALE" \
      >> "$RUNS/refiner.log" 2>&1 &
  rp=$!
  "$PY" -m megapose_core.cli.train coarse "${COMMON[@]}" --run-dir "$RUNS/coarse" --batch-size 4 --max-minutes "$TOTAL" \
      >> "$RUNS/coarse.log" 2>&1 &
  cp=$!
  wait $rp $cp
  for run in refiner coarse; do
    "$PY" -m megapose_core.cli.train holdout --run-dir "$RUNS/$run" --data "$DATA" --threads 2 \
        | tee -a "$RUNS/holdout.log"
  done
done
"$PY" - "$RUNS" <<'EOF'
import csv, sys, pathlib
rows = list(csv.DictReader(open(pathlib.Path(sys.argv[1]) / "refiner" / "holdout.csv")))
last = rows[-1]
frac = float(last["rot_deg_it5"]) / float(rows[0]["rot_deg_start"])
print(f"[train_cpu] held-out rotation error after 5 iterations: {float(last['rot_deg_it5']):.2f} deg = "
      f"{100 * frac:.0f} % of the start ({float(rows[0]['rot_deg_start']):.2f} deg): "
      + ("left the plateau" if frac < 0.8 else "stop rule: not below 80 %, the CPU run stops here"))
EOF
