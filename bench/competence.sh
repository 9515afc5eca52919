#!/usr/bin/env bash
# The competence measurements quoted in docs/policy.md ("Competence"), from the pinned
# demonstrations (`mpreg demos record --n 15 --seed 0`, recorded by the script if absent).
# Each line of runs/competence/*.jsonl is one training seed: training time, iterations/s,
# success per condition class (40 rollouts) with Wilson 95 %: env seeds 800 000-800 039 for
# the state preset (the final table), 500 000-500 039 for the image preset (as measured).
# Usage: bash bench/competence.sh   (from the repository root, after `make demo`)
# Cost on a 2-core machine: about 15 min per state training and 45 min for the image one on
# an idle core, plus about 4 min of rollouts per state checkpoint.
set -euo pipefail
PY=${PY:-.venv/bin/python}
OUT=${OUT:-runs/competence}
mkdir -p "$OUT"
export OMP_NUM_THREADS=1 MUJOCO_GL=${MUJOCO_GL:-egl}
# 1. the state preset, two training seeds side by side (one core each)
for seed in 0 1; do
  $PY bench/competence.py --preset cpu-object --seeds $seed --n 40 --out "$OUT" \
    > "$OUT/cpu-object-seed$seed.jsonl" &
done
wait
# 2. the image preset: seen against lighting on the same checkpoint
# (measured with --override iterations=10000; the preset's 12 000 is the next measurement)
$PY bench/competence.py --preset cpu-image --seeds 0 --n 40 --conditions seen,lighting \
  --override iterations=10000 --seed0 500000 --demos "$OUT/demos-image64" --out "$OUT" \
  > "$OUT/cpu-image-seed0.jsonl"
# 3. training cost per iteration of every preset, side by side in one process
$PY bench/bench_policy.py --skip-paper --train-iters 100 --rounds 3 > "$OUT/bench_policy.json"
cat "$OUT"/*.jsonl
# 4. issue 23's ablation table (docs/policy.md, "Competence, second attempt"): every
# configuration x training seed, resumable (lines already in $OUT/competence_recovery.jsonl are
# kept; copy docs/competence-recovery.jsonl there to print the committed table without training)
OUT="$OUT" bash bench/competence_recovery.sh
