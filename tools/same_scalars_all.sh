#!/usr/bin/env bash
# A short run of every method, for tools/same_scalars.py: run it from the code before a refactor and after it,
# then compare the two folders run by run.
#   bash tools/same_scalars_all.sh CODE_DIR OUT_DIR     # CODE_DIR: a checkout (e.g. a git worktree of the old commit)
#   for r in OUT_OLD/*/; do python tools/same_scalars.py "$r" "OUT_NEW/$(basename "$r")"; done
# About 15 minutes of one core on a 2-core AMD EPYC (2000-step SAC runs, seed 3, every 1000 steps evaluated).
set -u
code=$(cd "$1" && pwd); out=$(mkdir -p "$2" && cd "$2" && pwd); py=${PYTHON:-python}
sac="--env-id Hopper-v4 --seed 3 --total-timesteps 2000 --learning-starts 500 --eval-freq 1000 --log-freq 100"
status=0
for m in dense plad "plad --plad-reading text" magnitude random static set rigl rlx2; do
  name=sac-$(echo "$m" | tr -d ' -')
  extra=""; case $m in set|rigl|rlx2) extra="--mask-update-freq 500";; plad*) extra="--collection-after-reset 300";; esac
  (cd "$code" && $py plad_sac_jax.py $sac --prune-method $m $extra --runs-dir "$out" --run-name "$name" \
     > "$out/$name.log" 2>&1) || { echo "$name failed: $out/$name.log"; status=1; }
done
dqn="--seed 3 --total-timesteps 2000 --learning-starts 500 --buffer-size 5000 --log-freq 100"
for m in dense plad; do
  extra=""; [ $m = plad ] && extra="--collection-after-reset 500 --memory-reset-interval 1000"
  (cd "$code" && $py plad_dqn_jax.py $dqn --prune-method $m $extra --runs-dir "$out" --run-name "dqn-$m" \
     > "$out/dqn-$m.log" 2>&1) || { echo "dqn-$m failed: $out/dqn-$m.log"; status=1; }
done
exit $status
