#!/usr/bin/env bash
# The tests marked `slow` (local and external Dask clusters, whole-city and incremental
# builds, the Wall Street real-CNN area, Vancouver when $BSDPIPE_VANCOUVER_WAREHOUSE is set,
# the `bsdpipe bench search` and `bench graph` commands end to end):
# out of CI, which runs `python -m pytest -q tests` (pyproject's addopts deselect them).
# Usage: bash bench/slow_tests.sh [pytest args...]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
export PREFECT_HOME="${PREFECT_HOME:-$(mktemp -d)}"
export PREFECT_SERVER_ANALYTICS_ENABLED=false
export PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS=90
export MPLBACKEND=Agg
exec "$PY" -m pytest -q -n 0 -m slow tests "$@"  # one process: the Dask tests start clusters
