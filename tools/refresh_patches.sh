#!/usr/bin/env bash
# Rebase docs/copy-and-modify/*.patch on today's plad_sac_jax.py (after an edit moved the lines they touch):
# each is applied to a fresh copy (patch(1) finds a moved hunk) and written again as a diff of that copy.
#   bash tools/refresh_patches.sh        (from the repository root; tests/test_house.py fails on a stale patch)
set -euo pipefail
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
for p in docs/copy-and-modify/*.patch; do
    mkdir -p "$work/a" "$work/b"
    cp plad_sac_jax.py "$work/a/my_sac_variant.py"
    cp plad_sac_jax.py "$work/b/my_sac_variant.py"
    patch -s --no-backup-if-mismatch "$work/b/my_sac_variant.py" < "$p"
    (cd "$work" && diff -u a/my_sac_variant.py b/my_sac_variant.py | sed '1,2s/\t.*//') > "$p.new" || true
    mv "$p.new" "$p"
    echo "refreshed $p"
done
