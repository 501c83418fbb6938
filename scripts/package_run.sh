#!/usr/bin/env bash
# Turn a finished training run into a policy folder for the results table: its actors, checkpoint and log, and the
# teacher's evaluation over the paper's protocol on easy, medium and hard (no student, no export: see ship_policy.sh).
#
#   scripts/package_run.sh RUN_DIR DEST_DIR LABEL
#   scripts/package_run.sh runs/none-box-s0 policies/box/ec-informappo-none-box-s0 "EC-InforMAPPO (5M, hard only) (trained on box worlds)"
#
# EPISODES (default 1000) and SEED (default 1000000) are the paper's evaluation protocol; PLACEMENT (default box).
set -euo pipefail
run=${1:?run folder}; dest=${2:?destination folder}; label=${3:?results-table label}
episodes=${EPISODES:-1000}; seed=${SEED:-1000000}; placement=${PLACEMENT:-box}
export OMP_WAIT_POLICY=PASSIVE
[ -f "$run/actor.pt" ] || { echo "$run: no actor.pt (the run has not finished; snapshot it with scripts/snapshot_run.py)" >&2; exit 2; }
mkdir -p "$dest"
cp "$run"/actor*.pt "$run/checkpoint.pt" "$run/progress.csv" "$dest/"
for s in easy medium hard; do
  swarmnav eval --policy "$dest/actor.pt" --scenario "$s" --episodes "$episodes" --seed "$seed" --quiet \
    --placement "$placement" --label "$label" --json "$dest/eval_$s.json"
done
