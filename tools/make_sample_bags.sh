#!/usr/bin/env bash
# Regenerate the committed sample bags in bags/: one short generated sequence per action type
# (pick_targeted = test_pick3, pick_untargeted = test_pick_bad, move = test_move3), 320x240,
# compressed images, fixed seeds, face-marked proxies (--look marked: the shipped models' training data).
# Used by tests/test_replay.py and `motpose demo`.
# Usage: tools/make_sample_bags.sh        (FRAMES=N to change the length, default 30)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
FRAMES=${FRAMES:-30}
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT

motpose() { "$PY" -m motpose_ros.cli "$@"; }

for entry in "pick_targeted test_pick3 11" "pick_untargeted test_pick_bad 12" "move test_move3 13"; do
  read -r name split seed <<< "$entry"
  motpose generate --out "$TMP/data" --split "$split" --sequences 1 --frames "$FRAMES" \
    --resolution 320x240 --seed "$seed" --look marked --no-progress
  motpose bag convert "$TMP/data/$split" "$TMP/bags" --compressed --name "$name" --no-progress
done

mkdir -p bags
for name in pick_targeted pick_untargeted move; do
  rm -rf "bags/$name"
  mv "$TMP/bags/$name" "bags/$name"
done
du -sh bags/*
