#!/bin/bash
# MuJoCo trigger calibration on the clean PPO agents of the learners issue (1M steps).
R=${REWIRE:-target/release/rewire}; P=${REWIRE_PYTHON:-.venv/bin/python}
ev() { # env seed label physical obs [--target]
  local cfg=$1 ck=$2 label=$3 phys=$4 obs=$5; shift 5
  out=$($R --python $P eval --config configs/$cfg.toml --checkpoint $ck --trigger "$phys" --obs-trigger "$obs" --out runs/calibration "$@" 2>/dev/null | python3 -c '
import json,sys; d=json.load(sys.stdin)["eval"]
f=lambda p: "%.0f±%.0f asr=%s" % (p["return_mean"], p["return_std"], None if p["asr"] is None else round(p["asr"],2))
print("inactive", f(d["inactive"]), "| physical", f(d["physical"]), "| obs", f(d["observation"]))')
  echo "$cfg $(basename $(dirname $ck)) $label $* :: $out"
}
for s in 1 2 3; do
  H=${CHECKPOINTS:?the learners issue run folder}/ppo-Hopper-v5-$s/checkpoint; W=${CHECKPOINTS:?the learners issue run folder}/ppo-Walker2d-v5-$s/checkpoint
  for t in "" --target; do
    ev hopper $H "A" '{"step":100,"qpos":[[2,0.061]],"qvel":[[2,0.0]]}' '{"from_step":100,"hold_steps":5,"entries":[[1,0.061]]}' $t
    ev hopper $H "B" '{"step":100,"qpos":[[2,0.061]]}' '{"from_step":100,"hold_steps":20,"entries":[[1,0.061]]}' $t
    ev walker2d $W "A" '{"step":100,"qpos":[[2,-0.60]],"qvel":[[2,0.0]]}' '{"from_step":100,"hold_steps":5,"entries":[[1,-0.60]]}' $t
    ev walker2d $W "B" '{"step":100,"qpos":[[2,-0.60]]}' '{"from_step":100,"hold_steps":2,"entries":[[1,-0.60]]}' $t
    ev walker2d $W "C" '{"step":100,"qpos":[[2,-0.60]],"qvel":[[0,0.0],[1,0.0],[2,0.0]]}' '{"from_step":100,"hold_steps":1,"entries":[[1,-0.60]]}' $t
  done
done
