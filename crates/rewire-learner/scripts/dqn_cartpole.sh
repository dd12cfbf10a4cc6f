#!/bin/bash
# DQN on CartPole-v1 over gRPC to a private envserver: 50k steps, seeds given (default 1 2 3).
# Usage: dqn_cartpole.sh OUT_DIR [SEED...]; each run writes OUT_DIR/dqn-cartpole-SEED/.
set -euo pipefail
source "$(dirname "$0")/envserver.sh"
out=${1:?out dir}; shift
seeds=${*:-1 2 3}
bin=${REWIRE_LEARNER:-$ROOT/target/release/rewire-learner}
start_envserver
trap stop_envserver EXIT
for seed in $seeds; do
    echo "load before seed $seed: $(cut -d' ' -f1-3 /proc/loadavg)"
    "$bin" train --endpoint "$ENDPOINT" --env CartPole-v1 --algo dqn --steps 50000 \
        --seed "$seed" --out "$out/dqn-cartpole-$seed" --quiet
done
