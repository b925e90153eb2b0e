#!/bin/bash
# Alternate an earlier revision's src/ (extracted to a temporary folder) with this checkout's on
# benchmarks/inference.py, ROUNDS times, so both see the same machine load; prints the ms/scan rows.
# usage: benchmarks/compare_revision.sh REV [ROUNDS] [-- extra inference.py options]
set -euo pipefail
rev=${1:?usage: benchmarks/compare_revision.sh REV [ROUNDS] [-- options]}
rounds=${2:-3}
shift $(( $# >= 2 ? 2 : 1 ))
[[ ${1:-} == "--" ]] && shift
repo=$(cd "$(dirname "$0")/.." && pwd)
python=${PYTHON:-python}
base=$(mktemp -d)
trap 'rm -rf "$base"' EXIT
git -C "$repo" archive "$rev" src | tar -x -C "$base"
options=(--threads 1 --skip-naive --repeats 5 --clock cpu "$@")
for i in $(seq "$rounds"); do
  echo "== round $i $rev"
  PYTHONPATH="$base/src" "$python" "$repo/benchmarks/inference.py" "${options[@]}" | grep -E "ms/scan|allocator"
  echo "== round $i this checkout"
  PYTHONPATH="$repo/src" "$python" "$repo/benchmarks/inference.py" "${options[@]}" --maps \
    | grep -E "ms/scan|build_maps|allocator"
done
