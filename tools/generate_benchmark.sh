#!/usr/bin/env bash
# The faces-look benchmark split sets (the generator's default look, `--look faces`), fixed seeds
# that no earlier data set used (those used 0-4 and 11-13):
#   train  seed 231: 3 actions x 1,536 sequences x 6 frames  -> data/synpick_lite_faces
#   test   seed 232: 3 actions x 5 sequences x 45 frames     -> data/synpick_lite_faces_test
#   final  seed 233: 3 actions x 5 sequences x 45 frames     -> data/synpick_lite_faces_final
# 320x240, 6 objects per scene, as the marked benchmark before it (tools/reproduce_results.sh: seeds
# 4 and 2, --look marked). `test` is for model selection and A/Bs; `final` is the unseen split
# for the reported numbers, evaluated once per shipped model.
# Usage: tools/generate_benchmark.sh [train|test|final ...]   (default: all three; WORKERS=N, default 2)
# An interrupted run resumes where it stopped: finished sequences are kept (--resume).
set -euo pipefail
cd "$(dirname "$0")/.."
M=${M:-.venv/bin/motpose}
WORKERS=${WORKERS:-2}
COMMON=(--resolution 320x240 --objects 6 --look faces --workers "$WORKERS" --resume)
TRAIN_SPLITS=(train_pick3 train_move3 train_pick_bad)
TEST_SPLITS=(test_pick3 test_move3 test_pick_bad)

SETS=("$@")
[ ${#SETS[@]} -gt 0 ] || SETS=(train test final)

for name in "${SETS[@]}"; do
  case $name in
    train|test|final) ;;
    *) echo "unknown set '$name': expected train, test or final" >&2; exit 2 ;;
  esac
done
for name in "${SETS[@]}"; do
  case $name in
    train) $M generate --out data/synpick_lite_faces --split "${TRAIN_SPLITS[@]}" --sequences 1536 \
             --frames 6 --seed 231 "${COMMON[@]}" ;;
    test)  $M generate --out data/synpick_lite_faces_test --split "${TEST_SPLITS[@]}" --sequences 5 \
             --frames 45 --seed 232 "${COMMON[@]}" ;;
    final) $M generate --out data/synpick_lite_faces_final --split "${TEST_SPLITS[@]}" --sequences 5 \
             --frames 45 --seed 233 "${COMMON[@]}" ;;
  esac
done
