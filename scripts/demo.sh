#!/usr/bin/env bash
# Set up (first run only) and run the main job: `helios demo` on the embedded simulated default.
# Extra arguments go to `helios demo`, e.g. `bash scripts/demo.sh --preset tiny`.
set -euo pipefail
. "$(dirname "${BASH_SOURCE[0]}")/setup-env.sh"
cd "$ROOT"
exec helios demo "$@"
