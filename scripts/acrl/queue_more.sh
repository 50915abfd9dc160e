#!/usr/bin/env bash
# Seeds 3 and 4 of HC+O and H+M (50k steps, every mode), after queue.sh: 5 seeds in all.
#   nohup bash scripts/acrl/queue_more.sh > runs/acrl_50k/queue_more.log 2>&1 &
set -u
cd "$(dirname "$0")/../.."
while [ -n "${WAIT_PID:-}" ] && kill -0 "$WAIT_PID" 2>/dev/null; do sleep 10; done
PY=.venv/bin/python
COMMON="num_envs=16 train.num_steps=128 threads=1 progress=false"
ROOT_DIR=runs/acrl_50k
for seed in 3 4; do
  for task in h_m hc_o; do
    for mode in none detached straight_through implicit implicit_penalty; do
      dir="$ROOT_DIR/$task/$mode/seed$seed"
      mkdir -p "$ROOT_DIR/$task/$mode"
      if [ -f "$dir/eval.json" ]; then echo "skip $dir"; continue; fi
      echo "$(date -u +%H:%M:%S) start $dir"
      nice -n 10 $PY examples/acrl.py task=$task mode=$mode seed=$seed total_steps=50000 \
        $COMMON hydra.run.dir="$dir" > "$dir.log" 2>&1 || echo "FAILED $dir"
      echo "$(date -u +%H:%M:%S) done $dir"
    done
  done
done
echo "$(date -u +%H:%M:%S) queue_more finished"
