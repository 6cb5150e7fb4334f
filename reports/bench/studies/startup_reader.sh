#!/bin/bash
# Start-up before and after the standard-library URDF reader and the lazy pyarrow, in
# turns, 3 runs each (wall and CPU by /usr/bin/time), under nice -n 19 with one OpenMP thread.
# BEFORE: a folder holding the dcmik_cli of the commit before, e.g.
#   git archive 525d09b dcmik_cli | tar -x -C /tmp/before
# Run from anywhere; the worktree's .venv runs both (python -m dcmik_cli from each folder).
set -u
BEFORE=${1:?usage: startup_reader.sh BEFORE_FOLDER}
AFTER=$(cd "$(dirname "$0")/../../.." && pwd)
PY=$AFTER/.venv/bin/python
export OMP_NUM_THREADS=1
SOLVE="solve --urdf franka_panda/panda.urdf --ee-link panda_hand --method exact --pose 0.5,0.1,0.4"
OUT=$(mktemp -d)
echo "start $(date -u +%FT%H:%M:%S) $(uptime | sed 's/.*load/load/')"
for i in 1 2 3; do
  /usr/bin/time -f "torch-import wall %e cpu %U+%S" nice -n 19 "$PY" -c "import torch"
  for side in before after; do
    if [ "$side" = before ]; then cd "$BEFORE"; else cd "$AFTER"; fi
    /usr/bin/time -f "$side version wall %e cpu %U+%S" nice -n 19 "$PY" -m dcmik_cli --version > /dev/null
    /usr/bin/time -f "$side solve1 wall %e cpu %U+%S" nice -n 19 "$PY" -m dcmik_cli $SOLVE --out "$OUT/$side.json" > /dev/null
  done
done
echo "end $(date -u +%FT%H:%M:%S) $(uptime | sed 's/.*load/load/')"
for side in before after; do
  if [ "$side" = before ]; then cd "$BEFORE"; else cd "$AFTER"; fi
  nice -n 19 "$PY" -X importtime -m dcmik_cli $SOLVE --out "$OUT/$side.json" 2> "$OUT/$side.importtime" > /dev/null
  echo "$side: -X importtime, self and cumulative us (torch, yourdfpy, pyarrow and the dcmik modules that import them)"
  grep -E "\|\s{1,3}(torch|yourdfpy|dcmik_cli\.solutions|dcmik_cli\.datasets|dcmik_cli\.application|dcmik_cli\.cli\.app)$|\|\s+pyarrow$" "$OUT/$side.importtime"
done
cmp "$OUT/before.json" "$OUT/after.json" && echo "the solutions are byte-identical"
rm -rf "$OUT"
