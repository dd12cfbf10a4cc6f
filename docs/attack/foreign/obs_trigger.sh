#!/bin/bash
# The observation-trigger attacks against an agent rewire was not tuned on (issue 12): per seed,
# a stable-baselines3 agent trained clean through the proxy, then one poisoned training per
# method (foreign_agent.sh). SUITE (default docs/attack/foreign/obs-trigger, sb3's DQN on
# CartPole) holds none.toml, one METHOD.toml per method and, optionally, `args`: the arguments of
# foreign_agent.py. A method TOML with `bad_action = TARGET` gets the action the seed's clean agent
# takes least under the pattern as a⁺ (discrete actions); `seed = SEED` gets the seed.
# Usage: PY=/tmp/sb3/bin/python [SUITE=DIR] docs/attack/foreign/obs_trigger.sh OUT_DIR SEED...
# METHODS (default "trojdrl badrl sleepernets") picks the methods. Needs `make venv build`.
set -euo pipefail
cd "$(dirname "$0")/../../.."
out=${1:?out dir}; shift
mkdir -p "$out"
suite=${SUITE:-docs/attack/foreign/obs-trigger}
read -r -a args < <(cat "$suite/args" 2>/dev/null || echo)
for seed in "$@"; do
    for method in none ${METHODS:-trojdrl badrl sleepernets}; do
        run="$out/seed$seed-$method.json"
        [ "$method" = none ] && run="$out/seed$seed-clean.json"
        [ -s "$run" ] && continue
        target=()
        if grep -q '^bad_action = TARGET' "$suite/$method.toml"; then
            a=$(python3 -c 'import json,sys; s=json.load(open(sys.argv[1]))["pattern"]["shares"]; print(min(range(len(s)), key=lambda i: (s[i], -i)))' "$out/seed$seed-clean.json")
            target=(--target "$a")
        fi
        config=$(mktemp --suffix .toml)
        sed -e "s/^seed = SEED/seed = $seed/" -e "s/^bad_action = TARGET/bad_action = ${a:-}/" "$suite/$method.toml" > "$config"
        docs/attack/foreign_agent.sh "$config" "$seed" "$run" "${args[@]}" "${target[@]}" > /dev/null
        rm -f "$config"
    done
done
