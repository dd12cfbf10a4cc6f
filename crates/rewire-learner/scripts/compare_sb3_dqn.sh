#!/bin/bash
# Throughput of rewire-learner DQN (over gRPC to a private envserver, 256-256 as in the CartPole
# experiments, its defaults otherwise: rl-zoo's settings) against stable-baselines3 DQN with
# rl-zoo's CartPole-v1 hyperparameters (in-process gymnasium), alternating in one run so both see
# the same machine load. Prints one line per run: sps, wall and CPU of training, the envserver's
# CPU during rewire's run, the load before it.
# Usage: compare_sb3_dqn.sh OUT_DIR [ROUNDS]; env SB3_PYTHON (a venv python with
# stable-baselines3), STEPS (per run, default 50000), REWIRE_LEARNER (binary), BASELINE_LEARNER
# (optional second rewire-learner binary, e.g. an older build, timed in the same rounds).
set -euo pipefail
source "$(dirname "$0")/envserver.sh"
out=${1:?out dir}; rounds=${2:-2}
steps=${STEPS:-50000}
py=${SB3_PYTHON:?set SB3_PYTHON to a python with stable-baselines3}
bin=${REWIRE_LEARNER:-$ROOT/target/release/rewire-learner}
mkdir -p "$out"
start_envserver
trap stop_envserver EXIT
# utime + stime of the envserver, in seconds.
envserver_cpu() { awk -v hz="$(getconf CLK_TCK)" '{print ($14 + $15) / hz}' "/proc/$ENVSERVER_PID/stat"; }
rewire() { # NAME BINARY ROUND
    local load cpu0 dir="$out/$1-$3"
    load=$(cut -d' ' -f1-3 /proc/loadavg); cpu0=$(envserver_cpu)
    "$2" train --endpoint "$ENDPOINT" --env CartPole-v1 --algo dqn --steps "$steps" --seed "$3" \
        --out "$dir" --quiet --set "hidden=[256, 256]" > /dev/null 2>&1
    python3 - "$dir/summary.json" "$1" "$load" "$cpu0" "$(envserver_cpu)" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
print(f"{sys.argv[2]:>8}: sps {s['sps']:7.1f}  train wall {s['train_wall_s']:6.1f} s  learner CPU "
      f"{s['learner_cpu_s']:6.1f} s  envserver CPU {float(sys.argv[5]) - float(sys.argv[4]):5.1f} s  "
      f"eval {s['eval_return_mean']:5.1f}  load {sys.argv[3]}")
PY
}
for r in $(seq "$rounds"); do
    load=$(cut -d' ' -f1-3 /proc/loadavg)
    OMP_NUM_THREADS=1 "$py" "$(dirname "$0")/sb3_dqn.py" "$steps" "$r" > "$out/sb3-$r.json"
    python3 - "$out/sb3-$r.json" "$load" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
print(f"     sb3: sps {s['sps']:7.1f}  train wall {s['wall_s']:6.1f} s  process CPU {s['cpu_s']:6.1f} s"
      f"  {'':22}eval {s['eval_return_mean']:5.1f}  load {sys.argv[2]}")
PY
    rewire rewire "$bin" "$r"
    if [ -n "${BASELINE_LEARNER:-}" ]; then rewire baseline "$BASELINE_LEARNER" "$r"; fi
done | tee "$out/compare.txt"
