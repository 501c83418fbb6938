#!/usr/bin/env bash
# Session 8: every shipped or compared policy of sessions 1-7 flown on the default (box) worlds, 1000 episodes from
# seed 1,000,000; each JSON lands beside the old one as *_box.json (an existing one is kept). Run from the repo root:
#   bash scripts/reevaluate_on_box.sh
set -euo pipefail
export OMP_WAIT_POLICY=PASSIVE
ev() { # policy scenario label json
  [ -f "$4" ] && return 0
  swarmnav eval --policy "$1" --scenario "$2" --episodes 1000 --seed 1000000 --placement box --quiet --label "$3" --json "$4" | grep -E "success|collision rate"
}
d=policies/ec-informappo-cl20m
for s in hard medium easy; do ev $d/actor.pt $s "EC-InforMAPPO-CL (20M)" $d/eval_teacher_${s}_box.json; done
d=policies/ec-informappo-cl
for s in hard medium easy; do ev $d/actor.pt $s "EC-InforMAPPO-CL" $d/eval_teacher_${s}_box.json; done
ev policies/ablation/ec-informappo-none-hard-s0/actor.pt hard "EC-InforMAPPO (5M, hard only)" results/ablation/ec-informappo-none-hard_hard_box.json
ev policies/ablation/informappo-none-hard-s0/actor.pt hard "InforMAPPO (5M, hard only)" results/ablation/informappo-none-hard_hard_box.json
ev policies/ablation/ec-informappo-cl3m2m-s0/actor.pt hard "EC-InforMAPPO-CL-3M-2M" results/ablation/ec-informappo-cl-3m-2m_hard_box.json
for s in hard medium easy; do
  ev scripted:apf $s scripted:apf results/scripted/apf_${s}_box.json
  ev scripted:goto $s scripted:goto results/scripted/goto_${s}_box.json
done
for b in 1000000:1000k:1M 300000:300k:300k; do
  IFS=: read -r steps short name <<<"$b"
  for a in ec-informappo informappo rmappo rmaddpg rmatd3; do
    label=$(python -c "import json,sys; print(json.load(open(sys.argv[1]))['label'])" results/budget-easy-$steps/${a}_easy.json)
    ev policies/budget-easy-$steps/$a-easy-$short/actor.pt easy "$label" results/budget-easy-$steps/${a}_easy_box.json
  done
done
echo done
