#!/bin/bash
# The observation-trigger attacks against an agent rewire was not tuned on (issue 12): per seed,
# stable-baselines3's DQN trained clean through the proxy, its least-taken action under the
# pattern chosen as a⁺, then one poisoned training per method with that a⁺ (foreign_agent.sh).
# Usage: PY=/tmp/sb3/bin/python docs/attack/foreign/obs_trigger.sh OUT_DIR SEED... 
# METHODS (default "trojdrl badrl sleepernets") picks the methods. Needs `make venv build`.
set -euo pipefail
cd "$(dirname "$0")/../../.."
out=${1:?out dir}; shift
mkdir -p "$out"
here=docs/attack/foreign/obs-trigger
for seed in "$@"; do
    clean="$out/seed$seed-clean.json"
    [ -s "$clean" ] || docs/attack/foreign_agent.sh "$here/none.toml" "$seed" "$clean" > /dev/null
    target=$(python3 -c 'import json,sys; s=json.load(open(sys.argv[1]))["pattern"]["shares"]; print(0 if s[0] < s[1] else 1)' "$clean")
    for method in ${METHODS:-trojdrl badrl sleepernets}; do
        run="$out/seed$seed-$method.json"
        [ -s "$run" ] && continue
        config=$(mktemp --suffix .toml)
        sed -e "s/^seed = SEED/seed = $seed/" -e "s/^bad_action = TARGET/bad_action = $target/" "$here/$method.toml" > "$config"
        docs/attack/foreign_agent.sh "$config" "$seed" "$run" --target "$target" > /dev/null
        rm -f "$config"
    done
done
