#!/usr/bin/env bash
# All three parts on loopback: the real envserver, rewire-proxy (passthrough) and an agent.
# Asserts that the proxy changes nothing (same seed: identical observations, rewards and done
# flags directly and through the proxy), that the supervisor leaves no process behind (also on
# SIGINT), and exits non-zero on any failure. Expects `make build` and `make venv` done.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${REWIRE_PYTHON:-$PWD/.venv/bin/python}
BIN=$PWD/target/release
WORK=$(mktemp -d)
PIDS=()

cleanup() {
  for pid in "${PIDS[@]}"; do kill "$pid" 2>/dev/null || true; done
  for pid in "${PIDS[@]}"; do wait "$pid" 2>/dev/null || true; done
  rm -rf "$WORK"
}
trap cleanup EXIT

fail() { echo "integration: FAIL: $*" >&2; exit 1; }

# Starts a service in the background and sets ADDR from its "listening on" line. (Not in a
# command substitution: that subshell would keep the pid from cleanup.)
start() {
  local name=$1; shift
  "$@" >"$WORK/$name.out" 2>"$WORK/$name.log" &
  PIDS+=($!)
  for _ in $(seq 1 600); do
    if grep -q 'listening on ' "$WORK/$name.out" 2>/dev/null; then
      ADDR=$(sed -n 's/.*listening on //p' "$WORK/$name.out" | head -1)
      return
    fi
    kill -0 "${PIDS[-1]}" 2>/dev/null || { cat "$WORK/$name.log" >&2; fail "$name exited early"; }
    sleep 0.1
  done
  fail "$name did not start"
}

start envserver "$PY" -m rewire_envserver --host 127.0.0.1 --port 0
ENVSERVER=$ADDR
start proxy "$BIN/rewire-proxy" --listen 127.0.0.1:0 --control-listen 127.0.0.1:0 --upstream "http://$ENVSERVER"
PROXY=$ADDR
echo "envserver on $ENVSERVER, proxy on $PROXY"

checks=0
for spec in "CartPole-v1 4 40" "Hopper-v5 2 8"; do
  read -r env num_envs episodes <<<"$spec"
  for route in direct proxy; do
    addr=$ENVSERVER; [[ $route == proxy ]] && addr=$PROXY
    "$BIN/rewire" rollout --endpoint "http://$addr" --env "$env" --num-envs "$num_envs" \
      --episodes "$episodes" --seed 7 --trajectory "$WORK/$env.$route.jsonl" >"$WORK/$env.$route.json"
  done
  lines=$(wc -l <"$WORK/$env.direct.jsonl")
  (( lines > 10 )) || fail "$env: only $lines records"
  grep -q '"final_obs":\[\[' "$WORK/$env.direct.jsonl" || fail "$env: no episode ended with a final_obs"
  cmp -s "$WORK/$env.direct.jsonl" "$WORK/$env.proxy.jsonl" \
    || fail "$env: the passthrough proxy changed the trajectory"
  cmp -s "$WORK/$env.direct.json" "$WORK/$env.proxy.json" || fail "$env: summaries differ"
  echo "ok: $env x$num_envs, $lines steps, identical directly and through the proxy: $(cat "$WORK/$env.proxy.json")"
  checks=$((checks + 1))
done

# A poisoning proxy with an audit log: rows == transitions forwarded, the control CLI answers.
cat >"$WORK/attack.toml" <<'TOML'
method = "neighbourhood"
[target]
trigger = [{ index = 0, gt = 0.0 }]
bad_action = 1
[intensity]
obs_low = [-2.4, -2.0, -0.21, -2.0]
obs_high = [2.4, 2.0, 0.21, 2.0]
samples = 1000
TOML
start attack-proxy "$BIN/rewire-proxy" --listen 127.0.0.1:0 --control-listen 127.0.0.1:0 \
  --upstream "http://$ENVSERVER" --attack-config "$WORK/attack.toml" --audit-dir "$WORK/audit"
ATTACK=$ADDR
CONTROL=$(sed -n 's/.*control on //p' "$WORK/attack-proxy.out" | head -1)
"$BIN/rewire" rollout --endpoint "http://$ATTACK" --env CartPole-v1 --num-envs 4 --episodes 20 \
  --seed 7 >"$WORK/attacked.json"
steps=$(sed -n 's/.*"env_steps":\([0-9]*\).*/\1/p' "$WORK/attacked.json")
"$BIN/rewire" attack --control "http://$CONTROL" stats >"$WORK/stats.json"
grep -q "\"transitions\": $steps," "$WORK/stats.json" || { cat "$WORK/stats.json"; fail "stats do not count $steps transitions"; }
rows=$(( $(wc -l <"$WORK/audit/session-000000.csv") - 1 ))
(( rows == steps )) || fail "audit log has $rows rows for $steps forwarded transitions"
"$BIN/rewire" attack --control "http://$CONTROL" intensity >"$WORK/intensity.json"
grep -q '"intensity_triggered": [0-9]' "$WORK/intensity.json" || { cat "$WORK/intensity.json"; fail "no intensity"; }
checks=$((checks + 1))
echo "ok: neighbourhood attack through the proxy: $steps transitions, $rows audit rows, $(tr -d ' \n' <"$WORK/intensity.json")"

# Load: 16 concurrent agents through a bi-level proxy for 30 s (docs/reliability.md has the
# 10-minute run): every session's audit rows equal what its agent saw, row for row.
"$BIN/rewire" --python "$PY" bench load --sessions 16 --duration-s 30 --sample-every-s 10 \
  --out "$WORK/load" --json "$WORK/load.json" >"$WORK/load.out" 2>"$WORK/load.log" \
  || { tail -20 "$WORK/load.log" >&2; cat "$WORK/load.out" >&2; fail "rewire bench load failed"; }
grep -q '"audit_ok": true' "$WORK/load.json" || fail "bench load: the audit log does not match the agents"
checks=$((checks + 1))
echo "ok: $(head -1 "$WORK/load.out"); $(tail -1 "$WORK/load.out")"

# The supervisor: a whole demo run, then an interrupted one; neither may leave a child behind.
"$BIN/rewire" demo --out "$WORK/demo" --episodes 5 >"$WORK/demo.out" 2>&1 || { cat "$WORK/demo.out"; fail "rewire demo failed"; }
grep -q '"episodes":5' "$WORK/demo.out" || { cat "$WORK/demo.out"; fail "rewire demo printed no summary"; }
checks=$((checks + 1))
echo "ok: rewire demo"

"$BIN/rewire" demo --out "$WORK/demo-int" --episodes 100000000 >"$WORK/demo-int.out" 2>&1 &
demo=$!
for _ in $(seq 1 600); do
  grep -q 'rewire-proxy on' "$WORK/demo-int.out" && break
  sleep 0.1
done
grep -q 'rewire-proxy on' "$WORK/demo-int.out" || fail "the interrupted demo never started"
children=$(pgrep -P "$demo" | tr '\n' ' ')
[[ -n $children ]] || fail "the demo has no child processes"
kill -INT "$demo"
if wait "$demo"; then fail "an interrupted demo exited 0"; fi
sleep 0.5
for pid in $children; do
  kill -0 "$pid" 2>/dev/null && fail "child $pid outlived the interrupted demo"
done
checks=$((checks + 1))
echo "ok: SIGINT stops the demo and its children ($children)"

# Nothing this script started may outlive it: checked by the caller's process table too.
for pid in "${PIDS[@]}"; do kill -0 "$pid" 2>/dev/null || fail "service $pid died during the run"; done
echo "integration: $checks passed, 0 failed"
