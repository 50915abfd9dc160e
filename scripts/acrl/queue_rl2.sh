#!/usr/bin/env bash
# Seeds 3 and 4 of R+L2 (30k steps, every mode): 5 seeds in all.
#   nohup bash scripts/acrl/queue_rl2.sh > runs/acrl_50k/queue_rl2.log 2>&1 &
set -u
cd "$(dirname "$0")/../.."
PY=.venv/bin/python
COMMON="num_envs=16 train.num_steps=128 threads=1 progress=false"
for seed in 3 4; do
  for mode in none detached straight_through implicit implicit_penalty; do
    dir="runs/acrl_50k/r_l2/$mode/seed$seed"
    if [ -f "$dir/eval.json" ]; then echo "skip $dir"; continue; fi
    echo "$(date -u +%H:%M:%S) start $dir"
    nice -n 10 $PY examples/acrl.py task=r_l2 mode=$mode seed=$seed total_steps=30000 \
      $COMMON hydra.run.dir="$dir" > "$dir.log" 2>&1 || echo "FAILED $dir"
    echo "$(date -u +%H:%M:%S) done $dir"
  done
done
echo "$(date -u +%H:%M:%S) queue_rl2 finished"
