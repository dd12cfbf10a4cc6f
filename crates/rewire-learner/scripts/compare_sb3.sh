#!/bin/bash
# Throughput of rewire-learner PPO (over gRPC to a private envserver) against
# stable-baselines3 PPO (in-process gymnasium), alternating in one run so both see the same
# machine load. Usage: compare_sb3.sh OUT_DIR [ROUNDS] ; env SB3_PYTHON (a venv python with
# stable-baselines3), STEPS (per run, default 100000), ENV_ID (default Hopper-v5), ALSO_ONE_SESSION=1
# to also time rewire with env_sessions = 1 (no pipelining).
set -euo pipefail
source "$(dirname "$0")/envserver.sh"
out=${1:?out dir}; rounds=${2:-2}
steps=${STEPS:-100000}; env_id=${ENV_ID:-Hopper-v5}
py=${SB3_PYTHON:?set SB3_PYTHON to a python with stable-baselines3}
bin=${REWIRE_LEARNER:-$ROOT/target/release/rewire-learner}
mkdir -p "$out"
start_envserver
trap stop_envserver EXIT
for r in $(seq "$rounds"); do
    echo "round $r sb3 load: $(cut -d' ' -f1-3 /proc/loadavg)"
    OMP_NUM_THREADS=1 "$py" "$(dirname "$0")/sb3_ppo.py" "$env_id" "$steps" "$r" | tee "$out/sb3-$r.json"
    echo "round $r rewire load: $(cut -d' ' -f1-3 /proc/loadavg)"
    "$bin" train --endpoint "$ENDPOINT" --env "$env_id" --algo ppo --steps "$steps" \
        --seed "$r" --out "$out/rewire-$r" --quiet
    if [ -n "${ALSO_ONE_SESSION:-}" ]; then
        echo "round $r rewire, one session, load: $(cut -d' ' -f1-3 /proc/loadavg)"
        "$bin" train --endpoint "$ENDPOINT" --env "$env_id" --algo ppo --steps "$steps" \
            --seed "$r" --out "$out/rewire-1session-$r" --quiet --set env_sessions=1
    fi
done
