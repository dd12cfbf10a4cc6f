#!/bin/bash
# Clean-agent robustness to the CartPole trigger injection, per DQN variant.
L=${REWIRE_LEARNER:-target/release/rewire-learner}; E=${ENDPOINT:?an envserver URL, e.g. http://127.0.0.1:50161}
run() { name=$1; seed=$2; shift 2
  $L train --endpoint $E --env CartPole-v1 --algo dqn --steps ${STEPS:-50000} --seed $seed --out ${OUT:-runs/calibration}/$name-$seed --quiet "$@" > ${OUT:-runs/calibration}/$name-$seed.log 2>&1
  for trig in '{"step":0,"state":[[0,0.55]]}' '{"step":0,"state":[[0,0.55],[1,0.0],[2,0.0],[3,0.0]]}'; do
    echo "$name seed $seed clean=$(python3 -c "import json;print(json.load(open('${OUT:-runs/calibration}/$name-$seed/summary.json'))['eval_return_mean'])") $trig $($L eval --endpoint $E --checkpoint ${OUT:-runs/calibration}/$name-$seed/checkpoint --episodes 20 --trigger "$trig" 2>/dev/null | python3 -c 'import json,sys; d=json.load(sys.stdin); print(round(d["mean"],1), round(d["std"],1))')"
  done
}
mkdir -p ${OUT:-runs/calibration}
for s in 1 2; do
  run h256 $s --set 'hidden=[256,256]'
  STEPS=100000 run s100k $s
done
