#!/usr/bin/env bash
# The test suite under stress (issue 17): three runs with a busy Python loop on one core beside it, then one run
# with the whole suite pinned to one core (taskset). Each run starts from a fresh clone's state: a new venv once,
# then a cold numba cache for every run, as CI has. Prints one line per run: exit code, wall time, pytest's tally.
#
# Usage: bash benchmarks/stress_suite.sh [REPO (default: this checkout)] [WORKDIR (default /tmp/umm-stress)]
# The clone needs ../shared beside it (the measurement files): WORKDIR's parent gets a link to REPO/../shared.
set -u
REPO=$(cd "${1:-$(dirname "$0")/..}" && pwd)
W=${2:-/tmp/umm-stress}
rm -rf "$W"; git clone -q "$REPO" "$W"
[ -e "$(dirname "$W")/shared" ] || ln -sfn "$REPO/../shared" "$(dirname "$W")/shared"
cd "$W"
python3 -m venv .venv && .venv/bin/pip install -q -e '.[test]' > /dev/null 2>&1
cold() { find . -path ./.venv -prune -o \( -name '*.nbi' -o -name '*.nbc' \) -print | xargs -r rm; }
echo "commit $(git rev-parse --short HEAD), $(nproc) cpus, $(date -u +%FT%TZ)"
for i in 1 2 3; do
  cold
  python3 -c 'while True: pass' & HOG=$!
  t0=$(date +%s)
  .venv/bin/python -m pytest -q -n 2 > "$W/run$i.log" 2>&1; rc=$?
  t1=$(date +%s); kill $HOG
  echo "run $i (a CPU hog beside it): rc=$rc, $((t1 - t0)) s: $(tail -1 "$W/run$i.log")"
done
cold
t0=$(date +%s)
taskset -c 0 .venv/bin/python -m pytest -q -n 2 > "$W/run4.log" 2>&1; rc=$?
t1=$(date +%s)
echo "run 4 (taskset -c 0: one core): rc=$rc, $((t1 - t0)) s: $(tail -1 "$W/run4.log")"
