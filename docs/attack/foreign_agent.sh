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
read -r env_port proxy_port control_port < <(.venv/bin/python -c '
import socket
ss = [socket.socket() for _ in range(3)]
for s in ss: s.bind(("127.0.0.1", 0))
print(*[s.getsockname()[1] for s in ss])')
.venv/bin/python -m rewire_envserver --host 127.0.0.1 --port "$env_port" > "$logs/envserver.log" 2>&1 &
pids=$!
trap 'kill $pids 2>/dev/null; wait 2>/dev/null || true' EXIT
"$bin/rewire-proxy" --listen "127.0.0.1:$proxy_port" --control-listen "127.0.0.1:$control_port" \
    --upstream "http://127.0.0.1:$env_port" --attack-config "$attack" > "$logs/proxy.log" 2>&1 &
pids="$pids $!"
# Both servers take seconds to start on a loaded machine: wait for the proxy's port (60 s at most).
for _ in $(seq 120); do (exec 3<>"/dev/tcp/127.0.0.1/$proxy_port") 2>/dev/null && break; sleep 0.5; done
"$py" docs/attack/foreign_agent.py --endpoint "127.0.0.1:$proxy_port" --seed "$seed" "$@" | tee "$out"
"$bin/rewire" attack --control "http://127.0.0.1:$control_port" stats > "${out%.json}-stats.json"
