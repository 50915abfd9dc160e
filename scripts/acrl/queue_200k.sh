#!/usr/bin/env bash
# HC+O at 200k steps (4x the 50k table's budget), every mode, one queue per core:
#   SEEDS="0 2 4" nohup bash scripts/acrl/queue_200k.sh > runs/acrl_200k/queue_a.log 2>&1 &
#   SEEDS="1 3"   nohup bash scripts/acrl/queue_200k.sh > runs/acrl_200k/queue_b.log 2>&1 &
# then: python -m acrl.report runs/acrl_200k results/acrl/hc_o_200k
# Another task or budget: TASK=h_m STEPS=100000 ROOT_DIR=runs/acrl_hm_100k SEEDS=... (same way).
set -u
cd "$(dirname "$0")/../.."
PY=.venv/bin/python
COMMON="num_envs=16 train.num_steps=128 threads=1 progress=false"
ROOT_DIR=${ROOT_DIR:-runs/acrl_200k}
TASK=${TASK:-hc_o}
STEPS=${STEPS:-200000}
for seed in ${SEEDS:-0 1 2 3 4}; do
  for mode in detached none straight_through implicit implicit_penalty; do
    dir="$ROOT_DIR/$TASK/$mode/seed$seed"
    mkdir -p "$ROOT_DIR/$TASK/$mode"
    if [ -f "$dir/eval.json" ]; then echo "skip $dir"; continue; fi
    echo "$(date -u +%H:%M:%S) start $dir"
    nice -n 10 $PY examples/acrl.py task=$TASK mode=$mode seed=$seed total_steps=$STEPS \
      $COMMON hydra.run.dir="$dir" > "$dir.log" 2>&1 || echo "FAILED $dir"
    echo "$(date -u +%H:%M:%S) done $dir"
  done
done
echo "$(date -u +%H:%M:%S) queue finished"
