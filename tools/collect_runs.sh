#!/usr/bin/env bash
# Copy each finished run of a sweep (its done.json written) into a folder of the repository, without its
# checkpoints, buffer and lock: the events, args.json, done.json and run_id that report.py reads.
#   tools/collect_runs.sh /work/study100k/runs docs/experiments/runs/study-100k
set -euo pipefail
src=$1 dst=$2
mkdir -p "$dst"
for run in "$src"/*/; do
    name=$(basename "$run")
    [ -f "$run/done.json" ] && [ ! -e "$dst/$name" ] || continue
    mkdir "$dst/$name.part"
    find "$run" -maxdepth 1 -type f ! -name writer.lock -exec cp -p {} "$dst/$name.part/" \;
    mv "$dst/$name.part" "$dst/$name"
    echo "collected $name"
done
