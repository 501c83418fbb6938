#!/usr/bin/env bash
# Turn a training run (finished, or its latest checkpoint) into a shipped policy folder: evaluate the teacher, distil a student,
# export both to ONNX, prove parity, evaluate the student (torch and ONNX), fly it in lockstep SIL.
#
#   scripts/ship_policy.sh RUN_DIR DEST_DIR LABEL
#   scripts/ship_policy.sh runs/ec-informappo-cl20m-s0 policies/ec-informappo-cl20m "EC-InforMAPPO-CL (20M)"
#
# Every figure lands as JSON in DEST_DIR (and results/sil/); `swarmnav table` turns them into docs/RESULTS.md.
# EPISODES (default 1000) and SEED (default 1000000) are the paper's evaluation protocol; DISTILL_ROUNDS (default 10)
# splits the distillation's 300k env steps into that many DAgger rounds; PLACEMENT (default box) is the obstacle
# placement of every world flown (docs/WORLD.md).
set -euo pipefail
run=${1:?run folder}; dest=${2:?destination folder}; label=${3:?results-table label}
episodes=${EPISODES:-1000}; seed=${SEED:-1000000}; placement=${PLACEMENT:-box}
export OMP_WAIT_POLICY=PASSIVE
mkdir -p "$dest" results/sil
if [ -f "$run/actor.pt" ]; then
  cp "$run/actor.pt" "$dest/actor.pt"
else  # a run still training: ship the actor of its latest checkpoint
  python -c "import sys; from swarmnav.train.checkpoint import actor_file_from_checkpoint as f; f(*sys.argv[1:])" \
    "$run/checkpoint.pt" "$dest/actor.pt"
fi
cp "$run/progress.csv" "$dest/progress.csv"
for s in easy medium hard; do
  swarmnav eval --policy "$dest/actor.pt" --scenario "$s" --episodes "$episodes" --seed "$seed" --quiet \
    --placement "$placement" --label "$label" --json "$dest/eval_teacher_$s.json"
done
swarmnav distill --teacher "$dest/actor.pt" --out "$dest/student.pt" --rounds "${DISTILL_ROUNDS:-10}" --placement "$placement"
for s in easy medium hard; do
  swarmnav eval --policy "$dest/student.pt" --scenario "$s" --episodes "$episodes" --seed "$seed" --quiet \
    --placement "$placement" --label "$label student" --json "$dest/eval_student_$s.json"
done
swarmnav export --policy "$dest/actor.pt" --out "$dest/teacher.onnx" --evaluation "$dest/eval_teacher_hard.json"
swarmnav export --policy "$dest/student.pt" --out "$dest/student.onnx" --evaluation "$dest/eval_student_hard.json"
swarmnav parity --policy "$dest/student.pt" --onnx "$dest/student.onnx" --json "$dest/parity_student.json"
swarmnav eval --policy "$dest/student.onnx" --scenario hard --episodes "$episodes" --seed "$seed" --quiet \
  --placement "$placement" --label "$label student (ONNX)" --json "$dest/eval_student_onnx_hard.json"
name=$(basename "$dest")
swarmnav sil --policy "$dest/student.onnx" --scenario hard --episodes "$episodes" --seed "$seed" --quiet \
  --placement "$placement" \
  --json "results/sil/${name}_lockstep_hard_$episodes.json"
