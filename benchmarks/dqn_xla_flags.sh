#!/usr/bin/env bash
# XLA's CPU library fusions on the DQN update: benchmarks/dqn_levers.py's "today" form, each XLA_FLAGS setting in its
# own process (XLA reads the flags once), settings interleaved over ROUNDS rounds.
#   taskset -c 1 bash benchmarks/dqn_xla_flags.sh
set -u
ROUNDS=${ROUNDS:-2}
PYTHON=${PYTHON:-python}
names=("none" "xnn-conv" "xnn-conv+dot" "onednn-conv" "ynn-conv")
flags=(""
       "--xla_cpu_experimental_xnn_fusion_type=LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION"
       "--xla_cpu_experimental_xnn_fusion_type=LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION,LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"
       "--xla_cpu_experimental_onednn_fusion_type=LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION"
       "--xla_cpu_experimental_ynn_fusion_type=LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION")
lscpu | grep 'Model name'
for r in $(seq "$ROUNDS"); do
    for i in "${!names[@]}"; do
        line=$(XLA_FLAGS="${flags[$i]}" "$PYTHON" "$(dirname "$0")/dqn_levers.py" --rounds 2 --calls 20 2>&1 | grep -E "today:|rror" | head -1)
        echo "round $r ${names[$i]}: ${line#"${line%%[![:space:]]*}"}"
    done
done
