#!/usr/bin/env bash
# Issue 21's supervision study, end to end and resumable: run it again after a kill and every
# step continues where it stopped (make_synthetic resumes an incomplete folder, train resumes from
# its last checkpoint, finished evaluations are skipped).
#   scripts/supervision_study.sh [DATA_DIR] [RUNS_DIR]      (defaults: data/synth runs)
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${1:-data/synth}
RUNS=${2:-runs}
[ -f "$DATA/COMPLETE" ] || python3 -m experiments.make_synthetic --preset=default --out="$DATA" --seed=0
for loss in weak weak+pose pose; do
  python3 -m experiments.train --config="configs/weak_study.py:$loss" --data_dir="$DATA" \
      --workdir="$RUNS/study_$loss" --noprogress
done
# why the weak run does what it does (BUILD_NOTES section 6), with FPFH on exactly the runs'
# validation pairs (the same random 1,000 of clusters/, every point of each ball): the plot's
# reference line; ~10 min
[ -f "$RUNS/study_diagnosis/diagnose_weak.json" ] || python3 -m experiments.diagnose_weak \
    --data_dir="$DATA" --run="$RUNS/study_weak" --output_dir="$RUNS/study_diagnosis" --fpfh
FPFH=$(python3 -c "import json,sys; print(round(json.load(open(sys.argv[1]))['fpfh']['fpr95'], 3))" \
    "$RUNS/study_diagnosis/diagnose_weak.json")
python3 -m experiments.plot_curves --runs="$RUNS/study_weak,$RUNS/study_weak+pose,$RUNS/study_pose" \
    --labels=weak,weak+pose,pose --reference="$FPFH:FPFH" --out=docs/supervision_study.png
for loss in weak weak+pose pose; do
  [ -f "$RUNS/study_$loss/eval_synth/results.json" ] || python3 -m experiments.evaluate \
      --dataset=synthetic --data_dir="$DATA" --checkpoint="$RUNS/study_$loss" \
      --output_dir="$RUNS/study_$loss/eval_synth" --methods=ours --max_pairs=100
done
[ -f "$RUNS/study_iss_fpfh/results.json" ] || python3 -m experiments.evaluate --dataset=synthetic \
    --data_dir="$DATA" --output_dir="$RUNS/study_iss_fpfh" --methods=iss_fpfh --max_pairs=100
# the real Oxford example pair (the original repository's example_data/), when this checkout has it
EXAMPLE=${EXAMPLE:-../shared/data/3dfeatnet_example}
if [ -d "$EXAMPLE" ]; then
  for loss in weak weak+pose pose; do
    [ -f "$RUNS/study_$loss/eval_example/results.json" ] || python3 -m experiments.evaluate \
        --dataset=example --data_dir="$EXAMPLE" --checkpoint="$RUNS/study_$loss" \
        --output_dir="$RUNS/study_$loss/eval_example" --methods=ours --trials=30
  done
fi
