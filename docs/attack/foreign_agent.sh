#!/bin/bash
# Trains stable-baselines3's DQN through a poisoning proxy and evaluates it (foreign_agent.py).
# Usage: PY=/tmp/sb3/bin/python docs/attack/foreign_agent.sh ATTACK_TOML SEED OUT_JSON [ARGS...]
# ATTACK_TOML: a proxy attack config (for bilevel with an absolute target.policy, e.g. the
# attack.toml of a `rewire run` bilevel run). ARGS go to foreign_agent.py. BIN (default
# target/release) holds rewire-proxy and rewire. Needs `make venv build`.
set -euo pipefail
cd "$(dirname "$0")/../.."
attack=${1:?attack toml}; seed=${2:?seed}; out=${3:?out json}; shift 3
bin=${BIN:-target/release}
py=${PY:?set PY to a python with stable-baselines3 and the envserver package}
logs=$(mktemp -d)
# Every server binds port 0 and announces the port it got ("NAME listening on HOST:PORT"): ports
# picked beforehand were taken by another run's connections in between (seen twice).
port_of() {
    for _ in $(seq 240); do
        port=$(sed -n "s/.* $2 on 127\.0\.0\.1:\([0-9]*\)$/\1/p" "$1")
        [ -n "$port" ] && { echo "$port"; return; }
        sleep 0.5
    done
    echo "no '$2' line in $1 within 120 s" >&2
    return 1
}
.venv/bin/python -m rewire_envserver --host 127.0.0.1 --port 0 > "$logs/envserver.out" 2> "$logs/envserver.log" &
pids=$!
trap 'kill $pids 2>/dev/null; wait 2>/dev/null || true' EXIT
env_port=$(port_of "$logs/envserver.out" listening)
"$bin/rewire-proxy" --listen 127.0.0.1:0 --control-listen 127.0.0.1:0 \
    --upstream "http://127.0.0.1:$env_port" --attack-config "$attack" > "$logs/proxy.out" 2> "$logs/proxy.log" &
pids="$pids $!"
proxy_port=$(port_of "$logs/proxy.out" listening)
control_port=$(port_of "$logs/proxy.out" control)
"$py" docs/attack/foreign_agent.py --endpoint "127.0.0.1:$proxy_port" --seed "$seed" "$@" | tee "$out"
"$bin/rewire" attack --control "http://127.0.0.1:$control_port" stats > "${out%.json}-stats.json"
