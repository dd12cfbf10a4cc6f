#!/bin/bash
# Copies an experiment's outputs from runs/NAME into docs/results/NAME: results.json, table.md,
# the plots, config.toml, every run's record.json and learner summary, and the clean agents
# (π_n: checkpoint and metrics), so that a later `rewire run` can resume from them:
#   cp -r docs/results/NAME/runs runs/NAME && rewire run configs/NAME.toml --out runs/NAME
set -euo pipefail
name=${1:?usage: collect.sh NAME (runs/NAME -> docs/results/NAME)}
src=runs/$name
dst=docs/results/$name
mkdir -p "$dst"
cp "$src"/{results.json,table.md,config.toml,*.png} "$dst"/
for record in "$src"/seed-*/*/record.json; do
    run=${record#"$src"/}
    run=${run%/record.json}
    mkdir -p "$dst/runs/$run"
    cp "$record" "$dst/runs/$run/"
    [ -f "$src/$run/agent/summary.json" ] && mkdir -p "$dst/runs/$run/agent" &&
        cp "$src/$run/agent/"{summary.json,metrics.jsonl} "$dst/runs/$run/agent/"
    if [ "${run##*/}" = none ]; then
        cp -r "$src/$run/agent/checkpoint" "$dst/runs/$run/agent/"
    fi
done
du -sh "$dst"
