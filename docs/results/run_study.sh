#!/usr/bin/env bash
# Regenerates docs/results/ from scratch: study v3, the simulated replication mpreg ran
# (data/protocols/sim-replication-v3.toml: 5 settings x 3 training runs of the cpu-object
# preset, 4 conditions x 48 trials per setting = 960 trials).
# About 6.7 core-hours on a 2-core machine (15 trainings of ~25 min, two at a time, then the
# trials). Resumable: rerun with RESUME=1 after an interruption; finished trainings and logged
# trials are kept (the ledger says what ran), a half-finished training resumes from last.pt.
# Usage: bash docs/results/run_study.sh   (from the repository root, after `make demo`)
set -euo pipefail
MPREG=${MPREG:-.venv/bin/mpreg}
OUT=${OUT:-runs/study-v3}
RESULTS=${RESULTS:-docs/results}
PROTOCOL=data/protocols/sim-replication-v3.toml
LEDGER="sqlite:///$OUT/ledger.db"
STAGE=${STAGE:-all}   # all | train (stop after the trainings) | trials (from the schedule on)

if [ "${RESUME:-0}" != 1 ]; then
  # a fresh start: no demonstrations, checkpoints or ledger from an earlier run are reused
  rm -rf -- "$OUT/demos" "$OUT/checkpoints" "$OUT/ledger.db" "$OUT/ledger.db-wal" "$OUT/ledger.db-shm"
fi
mkdir -p "$OUT" "$RESULTS"

if [ ! -f "$OUT/ledger.db" ]; then
  $MPREG ledger init --ledger "$LEDGER"
  # 1. the 15 demonstrations (deterministic: the protocol pins their sha256)
  $MPREG demos record --n 15 --seed 0 --out "$OUT/demos" --no-progress
  # 2. lock the protocol before any data
  $MPREG replicate init "$PROTOCOL" --ledger "$LEDGER" | tee "$RESULTS/protocol_sha256.txt"
fi
if [ "$STAGE" != trials ]; then
  # 3. train every setting x training seed with the protocol's weights (2 in parallel; each
  #    setting's first run before any second run)
  $MPREG train --locked --demos "$OUT/demos" --out "$OUT/checkpoints" --workers 2 \
    --ledger "$LEDGER" -q
fi
[ "$STAGE" = train ] && exit 0
# 4. the randomised, blinded schedule; 5. run it in the sim cell (a rerun runs what is left)
$MPREG replicate schedule --ledger "$LEDGER" --format json > "$OUT/schedule.json"
$MPREG run --runner sim --workers 2 -q --format json --ledger "$LEDGER" > "$OUT/run.json"
# 6. audit, report, verdict, power
$MPREG ledger verify --ledger "$LEDGER"
$MPREG replicate check --ledger "$LEDGER" --format json > "$RESULTS/check.json" || true
$MPREG report --ledger "$LEDGER" --out "$RESULTS" --figure-formats png,pdf,svg
$MPREG replicate verdict --ledger "$LEDGER" --format json > "$RESULTS/verdict.json"
$MPREG replicate verdict --ledger "$LEDGER" > "$RESULTS/verdict.txt"
$MPREG replicate power --protocol "$PROTOCOL" --icc-from-ledger --ledger "$LEDGER" \
  --format json > "$RESULTS/power.json"
$MPREG ledger head --ledger "$LEDGER" | tee "$RESULTS/ledger_head.txt"
$MPREG ledger head --all --ledger "$LEDGER" > "$RESULTS/ledger_heads.txt"
# what ran (protocol, every training with its checkpoint sha256 and time, schedule; no
# outcome), and the locked protocol's sha256 again, so a resumed run has it too
$MPREG replicate status --ledger "$LEDGER" --format json > "$RESULTS/status.json"
${PYTHON:-.venv/bin/python} -c 'import json, sys; print(json.load(open(sys.argv[1]))["protocol"]["sha256"])' \
  "$RESULTS/status.json" > "$RESULTS/protocol_sha256.txt"
$MPREG ledger export --ledger "$LEDGER" --out "$RESULTS/trials.csv"
