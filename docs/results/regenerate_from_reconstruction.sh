#!/usr/bin/env bash
# Regenerates this folder's report files from a RECONSTRUCTED study v3 ledger (the original
# ledger is lost): docs/results/reconstruct_ledger.py rebuilds it from trials.csv, the locked
# protocol and status.json (new chains: its heads differ from ledger_head*.txt, which stay the
# original run's, as do trials.csv, status.json and check.json).
# Usage: bash docs/results/regenerate_from_reconstruction.sh   (from the repository root)
set -euo pipefail
MPREG=${MPREG:-.venv/bin/mpreg}
PYTHON=${PYTHON:-.venv/bin/python}
OUT=${OUT:-runs/study-v3-reconstructed}
RESULTS=${RESULTS:-docs/results}
LEDGER="sqlite:///$OUT/ledger.db"
mkdir -p "$OUT"
rm -f -- "$OUT/ledger.db" "$OUT/ledger.db-wal" "$OUT/ledger.db-shm"
$PYTHON docs/results/reconstruct_ledger.py "$OUT/ledger.db"
$MPREG ledger verify --ledger "$LEDGER"
$MPREG report --ledger "$LEDGER" --out "$RESULTS" --figure-formats png,pdf,svg
$MPREG replicate verdict --ledger "$LEDGER" --format json > "$RESULTS/verdict.json"
COLUMNS=160 $MPREG replicate verdict --ledger "$LEDGER" > "$RESULTS/verdict.txt"
$MPREG replicate power --protocol data/protocols/sim-replication-v3.toml --icc-from-ledger \
  --simulate 4000 --ledger "$LEDGER" --format json > "$RESULTS/power.json"
