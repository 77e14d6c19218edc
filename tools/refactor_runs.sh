#!/usr/bin/env bash
# Short runs of every SAC method and of DQN dense and PlaD, one seed, for tools/same_scalars.py:
#   bash tools/refactor_runs.sh OUT_DIR        (from the repository root; two at a time, one a core)
# Run it on the code before a refactor and after, then compare each pair of folders.
set -euo pipefail
out=${1:?usage: bash tools/refactor_runs.sh OUT_DIR}
mkdir -p "$out"
S="--total-timesteps 3000 --learning-starts 500 --eval-freq 1000 --eval-episodes 2 --log-freq 250 --progress-freq 1000
   --track-wsr-freq 500 --hidden-dim 64 --batch-size 64 --buffer-size 5000 --checkpoint-freq 1500"
D="--total-timesteps 3000 --learning-starts 500 --buffer-size 5000 --log-freq 250 --progress-freq 1000
   --track-wsr-freq 1000 --checkpoint-freq 1500"
runs=(
  "sac-dense plad_sac_jax.py --prune-method dense"
  "sac-dense-layernorm plad_sac_jax.py --prune-method dense --dwr --dwr-form layernorm"
  "sac-plad-reference plad_sac_jax.py --prune-method plad --collection-after-reset 300"
  "sac-plad-text plad_sac_jax.py --prune-method plad --plad-reading text --memory-reset-interval 1000 --collection-after-reset 200 --prune-start 600 --prune-end 2400 --prune-freq 200"
  "sac-magnitude plad_sac_jax.py --prune-method magnitude --prune-freq 200"
  "sac-random plad_sac_jax.py --prune-method random --prune-freq 200"
  "sac-static plad_sac_jax.py --prune-method static"
  "sac-set plad_sac_jax.py --prune-method set --mask-update-freq 500"
  "sac-rigl plad_sac_jax.py --prune-method rigl --mask-update-freq 500"
  "sac-rlx2 plad_sac_jax.py --prune-method rlx2 --mask-update-freq 500 --nstep-delay 500 --buffer-adjust-interval 500 --buffer-min-size 1000"
  "dqn-dense plad_dqn_jax.py --prune-method dense"
  "dqn-plad plad_dqn_jax.py --prune-method plad --memory-reset-interval 1500 --collection-after-reset 500 --prune-start 600 --prune-end 2400 --prune-freq 200"
)
i=0
for r in "${runs[@]}"; do
  set -- $r
  name=$1; script=$2; shift 2
  common=$S; [[ $script == plad_dqn_jax.py ]] && common=$D
  taskset -c $((i % 2)) python "$script" $common "$@" --runs-dir "$out" --run-name "$name" > "$out/$name.log" 2>&1 &
  i=$((i + 1))
  (( i % 2 == 0 )) && wait
done
wait
for f in "$out"/*.log; do grep -q "step     3000/3000" "$f" || echo "did not finish: $f"; done
