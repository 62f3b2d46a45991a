#!/bin/bash
# bench rendering and bench servo of an old revision and of this tree, alternated in one run:
# old new old new. Usage: benchmarks/side_by_side.sh c6f724d [outdir]
set -u
rev=$1; out=${2:-/tmp/side_by_side}; here=$(cd "$(dirname "$0")/.." && pwd)
old=/tmp/side_by_side-$rev
[ -d "$old" ] || git -C "$here" worktree add --detach "$old" "$rev" -q
mkdir -p "$out"
for round in 1 2; do
  for side in old new; do
    if [ $side = old ]; then pp=$old; else pp=$here; fi
    for b in rendering servo; do
      (cd /tmp && OMNI_NUMBA_CACHE=/tmp/side_by_side-numba-$side "$here/.venv/bin/python" "$here/benchmarks/in_tree.py" "$pp" -m omni_server.cli bench $b \
        > "$out/$b-$side-$round.json" 2> "$out/$b-$side-$round.err")
      echo "$b $side $round rc $?"
    done
  done
done
