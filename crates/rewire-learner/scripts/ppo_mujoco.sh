#!/bin/bash
# PPO on a MuJoCo env over gRPC to a private envserver, 1M steps per seed.
# Usage: ppo_mujoco.sh ENV_ID OUT_DIR [SEED...]; each run writes OUT_DIR/ppo-ENV_ID-SEED/.
set -euo pipefail
source "$(dirname "$0")/envserver.sh"
env_id=${1:?env id}; out=${2:?out dir}; shift 2
seeds=${*:-1 2 3}
bin=${REWIRE_LEARNER:-$ROOT/target/release/rewire-learner}
steps=${STEPS:-1000000}
start_envserver
trap stop_envserver EXIT
for seed in $seeds; do
    echo "load before seed $seed: $(cut -d' ' -f1-3 /proc/loadavg)"
    "$bin" train --endpoint "$ENDPOINT" --env "$env_id" --algo ppo --steps "$steps" \
        --seed "$seed" --out "$out/ppo-$env_id-$seed" --quiet
done
