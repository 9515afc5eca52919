#!/usr/bin/env bash
# Regenerates study v2.0.0 from scratch (superseded by study v3, run_study.sh): the simulated
# replication under data/protocols/sim-replication-cpu.toml v2.0.0, as it ran. Its report
# goes to runs/study-v2/results/ (RESULTS=...), not docs/results/, which holds study v3; the
# committed v2.0.0 files are in git history (docs/results/README.md, "Superseded").
# About 45 minutes on 2 CPU cores (10 trainings of ~7.5 min, two at a time; 400 trials).
# Usage: bash docs/results/run_study_v2.sh   (from the repository root, after `make demo`)
set -euo pipefail
MPREG=${MPREG:-.venv/bin/mpreg}
OUT=${OUT:-runs/study}
RESULTS=${RESULTS:-runs/study-v2/results}
PROTOCOL=data/protocols/sim-replication-cpu.toml
LEDGER="sqlite:///$OUT/ledger.db"
# A fresh start: no demonstrations, checkpoints or ledger from an earlier run are reused.
rm -rf -- "$OUT/demos" "$OUT/checkpoints" "$OUT/ledger.db" "$OUT/ledger.db-wal" "$OUT/ledger.db-shm"
mkdir -p "$OUT" "$RESULTS"

$MPREG ledger init --ledger "$LEDGER"
# 1. the 15 demonstrations (deterministic: the protocol pins their sha256)
$MPREG demos record --n 15 --seed 0 --out "$OUT/demos" --no-progress
# 2. lock the protocol before any data
$MPREG replicate init "$PROTOCOL" --ledger "$LEDGER" | tee "$RESULTS/protocol_sha256.txt"
# 3. train every setting x training seed with the protocol's weights (2 in parallel)
$MPREG train --locked --demos "$OUT/demos" --out "$OUT/checkpoints" --workers 2 \
  --ledger "$LEDGER" -q
# 4. the randomised, blinded schedule; 5. run it in the sim cell
$MPREG replicate schedule --ledger "$LEDGER" --format json > "$OUT/schedule.json"
$MPREG run --runner sim --workers 2 -q --format json --ledger "$LEDGER" > "$OUT/run.json"
# 6. audit, report, verdict, power
$MPREG ledger verify --ledger "$LEDGER"
$MPREG replicate check --ledger "$LEDGER" --format json > "$RESULTS/check.json" || true
$MPREG report --ledger "$LEDGER" --out "$RESULTS" --figure-formats png,pdf,svg
$MPREG replicate verdict --ledger "$LEDGER" --format json > "$RESULTS/verdict.json"
$MPREG replicate verdict --ledger "$LEDGER" > "$RESULTS/verdict.txt"
$MPREG replicate power --protocol "$PROTOCOL" --format json > "$RESULTS/power.json"
$MPREG ledger head --ledger "$LEDGER" | tee "$RESULTS/ledger_head.txt"
$MPREG ledger export --ledger "$LEDGER" --out "$RESULTS/trials.csv"
