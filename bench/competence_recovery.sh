#!/usr/bin/env bash
# Issue 23's measurement (docs/policy.md, "Competence, second attempt"): `neither` weights of
# data/protocols/recovery-cpu.toml (λ_BC = 0.1, λ_eqv = 0; the criteria and magnitudes of
# sim-replication-cpu.toml, sim/conditions.py unchanged), >= 3 training seeds per
# configuration, 40 rollouts per condition class on env seeds 2 400 000 + i (fixed before any
# measurement, used for nothing else; the pilot used 2 200 000 + i), for:
#   recovery          cpu-object          on data/demos/seen-recovery-n15-seed0  (item 1)
#   contact           cpu-object-contact  on data/demos/seen-n15-seed0           (item 2 alone)
#   recovery-contact  cpu-object-contact  on data/demos/seen-recovery-n15-seed0  (both)
#   baseline          cpu-object          on data/demos/seen-n15-seed0 (neither change; the
#                     issue-12 figure, 253/480, was measured on other env seeds; measured last)
# and item 3 (less spread between seeds, same cost: same iterations and batch), each on
# recovery-contact (cpu-object-contact, recovery demonstrations) with one change, chosen
# before measuring (docs/policy.md, "Competence, second attempt"):
#   rc-noise          obs_noise_m=0.0005: 0.5 mm Gaussian offsets on the observed points
#   rc-lr3e-4         lr=0.0003: a third of the preset's peak learning rate (same cosine)
# and, since the cost-competence curve shows no evidence that 24 000 iterations saturate
# `cpu-object` and the target allows twice its training cost:
#   rc-noise-48k      rc-noise with iterations=48000 (2x cpu-object; same warm-up, cosine
#                     over the whole budget)
# and item 4, the image preset (cpu-image, 32 000 iterations: 5.5x cpu's cost) on the recovery
# demonstrations rendered at 64 px, training seeds $IMAGE_SEEDS (default "0 1 2", JOBS side by
# side; empty skips it),
# rolled out on seen and lighting (its own JSON lines: $OUT/competence_image.jsonl).
# Resumable: each (configuration, seed) is one JSON line in $OUT/competence_recovery.jsonl and
# is skipped when already there; an interrupted training resumes from its last.pt. The summary
# (pooled per class with Wilson 95 %, per-seed rates, worst seed, between-seed chi-square) is
# written to $OUT/competence_recovery_summary.jsonl and as docs/policy.md's markdown table to
# $OUT/competence_recovery_table.md (the image preset's: competence_image_table.md), then the
# training cost of the presets side by side (bench_policy.py, one process, interleaved rounds).
# Usage: bash bench/competence_recovery.sh   (from the repository root)
# Cost on this 2-core machine (two jobs side by side, one thread each): one 24 000-iteration
# training is 14 core-minutes idle (29 it/s), 25-40 under load, plus about 5 min of rollouts
# (160) per checkpoint (rc-noise-48k's trainings twice that): the 21 measurements of the seven
# configurations are about 7-10 h with JOBS=2 on an idle machine, the three image trainings
# (about 80 min each, side by side) 2.5-3 h more.
set -euo pipefail
PY=${PY:-.venv/bin/python}
OUT=${OUT:-runs/competence}
SEEDS=${SEEDS:-"0 1 2"}
CONFIGS=${CONFIGS:-"recovery recovery-contact contact rc-noise rc-lr3e-4 rc-noise-48k baseline"}
JOBS=${JOBS:-2}
N=${N:-40}
SEED0=${SEED0:-2400000}
PROTOCOL=${PROTOCOL:-data/protocols/recovery-cpu.toml}
mkdir -p "$OUT"
export OMP_NUM_THREADS=1 MUJOCO_GL=${MUJOCO_GL:-egl} PY OUT N SEED0 PROTOCOL
# numpy and torch on their AVX2 kernels (mpreg.runner.kernels): the measured lines were trained
# on an AVX2 machine, and an AVX-512 one trains other weights unless capped (docs/policy.md)
eval "$("$PY" -m mpreg.runner.kernels --export)"
jobs_list() {
  for cfg in $CONFIGS; do
    case $cfg in
      recovery) echo "recovery cpu-object seen-recovery-n15-seed0 -" ;;
      contact) echo "contact cpu-object-contact seen-n15-seed0 -" ;;
      recovery-contact) echo "recovery-contact cpu-object-contact seen-recovery-n15-seed0 -" ;;
      baseline) echo "baseline cpu-object seen-n15-seed0 -" ;;
      rc-noise) echo "rc-noise cpu-object-contact seen-recovery-n15-seed0 obs_noise_m=0.0005" ;;
      rc-lr3e-4) echo "rc-lr3e-4 cpu-object-contact seen-recovery-n15-seed0 lr=0.0003" ;;
      rc-noise-48k) echo "rc-noise-48k cpu-object-contact seen-recovery-n15-seed0 obs_noise_m=0.0005,iterations=48000" ;;
      *) echo "competence_recovery: unknown configuration $cfg" >&2; exit 2 ;;
    esac
  done
}
one() {  # tag preset demos overrides(comma-separated key=value, - for none) seed [jsonl conditions]
  local over=() kv cond=()
  if [ "$4" != - ]; then
    for kv in ${4//,/ }; do over+=(--override "$kv"); done
  fi
  if [ -n "${7:-}" ]; then cond=(--conditions "$7"); fi
  "$PY" bench/competence.py --tag "$1" --preset "$2" --demos "$3" "${over[@]}" --seeds "$5" \
    --n "$N" "${cond[@]}" --seed0 "$SEED0" --protocol "$PROTOCOL" --out "$OUT" \
    --jsonl "${6:-$OUT/competence_recovery.jsonl}" > /dev/null
}
export -f one
# Configuration-major: a run stopped early leaves whole configurations (all seeds) measured,
# in the issue's order (recovery first), not one seed of each.
jobs_list | while read -r tag preset demos over; do
  for seed in $SEEDS; do echo "$tag $preset $demos $over $seed"; done
done \
  | xargs -P "$JOBS" -L 1 bash -c 'one "$@"' _
# Pooled over seen, geometry and pose: under state observations `lighting` repeats `seen`
# exactly (the same env seeds; the state policy does not see the light), so counting it
# would count those rollouts twice. The markdown table is docs/policy.md's.
CLASSES=${CLASSES:-seen,geometry,pose}
"$PY" bench/competence.py --summarize "$OUT/competence_recovery.jsonl" --classes "$CLASSES" \
  > "$OUT/competence_recovery_summary.jsonl"
"$PY" bench/competence.py --summarize "$OUT/competence_recovery.jsonl" --classes "$CLASSES" \
  --table | tee "$OUT/competence_recovery_table.md"
# Item 4, the image preset with what (1)-(3) established that an image policy may use: the
# recovery demonstrations, rendered at 64 px from the pinned trajectories (actions and
# proprioception bit-identical to seen-recovery-n15-seed0); not the contact features (pin depth
# and bore offset are privileged state) nor the input noise (state only). 32 000 iterations:
# 5.5x the cpu preset's training cost at an image iteration's 2.07x (bench_policy.py,
# 2026-12-25), inside the issue's 6x. Rolled out
# on seen and lighting (lighting is live for an image policy), same env seeds.
IMAGE_SEEDS=${IMAGE_SEEDS:-"0 1 2"}
IMAGE_DEMOS="$OUT/demos-recovery-image64"
if [ -n "$IMAGE_SEEDS" ]; then
  if ! ls "$IMAGE_DEMOS"/*.npz >/dev/null 2>&1; then
    "$PY" -m mpreg.cli demos record --n 15 --seed 0 --disturbance 1 --obs-mode image \
      --image-size 64 --out "$IMAGE_DEMOS" -q > /dev/null
  fi
  # side by side, one core each (an image training is about 80 min at 7 it/s on one core of
  # the 2-core family-26 machine with the other training beside it)
  for seed in $IMAGE_SEEDS; do
    echo "image-recovery-32k cpu-image $IMAGE_DEMOS iterations=32000 $seed" \
      "$OUT/competence_image.jsonl seen,lighting"
  done | xargs -P "$JOBS" -L 1 bash -c 'one "$@"' _
  "$PY" bench/competence.py --summarize "$OUT/competence_image.jsonl" --classes seen,lighting \
    --table | tee "$OUT/competence_image_table.md"
fi
# The training cost of the presets side by side (one process, interleaved rounds)
"$PY" bench/bench_policy.py --presets cpu cpu-object cpu-object-contact cpu-recovery cpu-image \
  --train-iters 100 --rounds 3 > "$OUT/bench_policy_recovery.json"
