#!/usr/bin/env bash
# Set up (first run only), lint, and run the default test suite (CPU, no slow tests).
# Extra arguments go to pytest, e.g. `bash scripts/test.sh -m slow` for the heavy tests.
set -euo pipefail
. "$(dirname "${BASH_SOURCE[0]}")/setup-env.sh"
cd "$ROOT"
ruff check src tests benchmarks scripts
set +e
python -m pytest "$@"
rc=$?
set -e
# pytest exits 5 when no test was collected: that is a broken suite here, never a pass.
if [ "$rc" -eq 5 ]; then
  echo "error: pytest collected no tests" >&2
  exit 1
fi
exit "$rc"
