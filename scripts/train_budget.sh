#!/usr/bin/env bash
# Issue 7's common-budget comparison: train every algorithm of Table 2 from scratch on one scenario for
# the same number of env steps (seed 0), then evaluate each final actor over the paper's protocol.
#
#   BUDGET=300000 SCENARIO=easy [THREADS=1] scripts/train_budget.sh [ALGO ...]
#
# Runs go to runs/budget-<scenario>-<budget>/<algo>-s0 and are resumed when a checkpoint is there;
# evaluations go to results/budget-<scenario>-<budget>/<algo>_<scenario>.json, where `swarmnav table`
# finds them; each final actor.pt and progress.csv is copied to policies/budget-<scenario>-<budget>/
# <algo>-<scenario>-<budget/1000>k/ (small files, committed, read by `swarmnav curves`). EPISODES (default 1000) and SEED (default 1000000) are the paper's evaluation protocol.
set -euo pipefail
budget=${BUDGET:-300000}; scenario=${SCENARIO:-easy}
episodes=${EPISODES:-1000}; seed=${SEED:-1000000}
algos=("$@"); [ ${#algos[@]} -gt 0 ] || algos=(ec-informappo informappo rmappo rmaddpg rmatd3)
export OMP_WAIT_POLICY=PASSIVE
tag="budget-$scenario-$budget"
threads=${THREADS:-1}  # torch threads per run: 1 trains as fast as 2 here (docs/TRAINING.md)
if [ $((budget % 1000000)) -eq 0 ]; then shown="$((budget / 1000000))M"; else shown="$((budget / 1000))k"; fi
mkdir -p "runs/$tag" "results/$tag" "policies/$tag"
declare -A label=([ec-informappo]=EC-InforMAPPO [informappo]=InforMAPPO [rmappo]=RMAPPO [rmaddpg]=RMADDPG
                  [rmatd3]=RMATD3)
for algo in "${algos[@]}"; do
  out="runs/$tag/$algo-s0"
  if [ ! -f "$out/actor.pt" ]; then
    if [ -f "$out/checkpoint.pt" ]; then
      swarmnav train --out "$out" --resume --threads "$threads" --quiet
    else
      swarmnav train --algo "$algo" --curriculum none --scenario "$scenario" --steps "$budget" --seed 0 --out "$out" \
        --threads "$threads" --quiet
    fi
  fi
  keep="policies/$tag/$algo-$scenario-$((budget / 1000))k"
  mkdir -p "$keep" && cp "$out/actor.pt" "$out/progress.csv" "$keep/"
  swarmnav eval --policy "$out/actor.pt" --scenario "$scenario" --episodes "$episodes" --seed "$seed" --quiet \
    --label "${label[$algo]} ($shown, $scenario only)" --json "results/$tag/${algo}_$scenario.json"
done
