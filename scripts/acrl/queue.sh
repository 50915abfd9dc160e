#!/usr/bin/env bash
# The training queue behind results/acrl's 50k table (issue 13): one run at a time, niced, 1 thread.
#   nohup bash scripts/acrl/queue.sh > runs/acrl_50k/queue.log 2>&1 &
# Budget (2 shared cores): HC+O and H+M 50k steps, R+L2 30k steps, seeds 0-2, every mode.
set -u
cd "$(dirname "$0")/../.."
PY=.venv/bin/python
COMMON="num_envs=16 train.num_steps=128 threads=1 progress=false"
ROOT_DIR=runs/acrl_${BUDGET:-50k}
run() {  # task mode seed steps
  local dir="$ROOT_DIR/$1/$2/seed$3"
  if [ -f "$dir/eval.json" ]; then echo "skip $dir"; return; fi
  echo "$(date -u +%H:%M:%S) start $dir"
  nice -n 10 $PY examples/acrl.py task=$1 mode=$2 seed=$3 total_steps=$4 $COMMON \
    hydra.run.dir="$dir" > "$dir.log" 2>&1 || echo "FAILED $dir"
  echo "$(date -u +%H:%M:%S) done $dir"
}
for seed in 0 1 2; do
  for task in hc_o h_m; do
    for mode in none detached straight_through implicit implicit_penalty; do
      mkdir -p $ROOT_DIR/$task/$mode
      run $task $mode $seed 50000
    done
  done
done
for seed in 0 1 2; do
  for mode in none detached straight_through implicit implicit_penalty; do
    mkdir -p $ROOT_DIR/r_l2/$mode
    run r_l2 $mode $seed 30000
  done
done
echo "$(date -u +%H:%M:%S) queue finished"
