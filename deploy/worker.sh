#!/usr/bin/env bash
# A local Prefect server and a process worker for dicvd deployments, all on 127.0.0.1.
#   deploy/worker.sh start   -> starts server + worker, writes their PIDs to $PREFECT_HOME/dicvd-*.pid
#   deploy/worker.sh stop    -> stops exactly those PIDs
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
export DICVD_REPO=${DICVD_REPO:-$PWD}
export PREFECT_HOME=${PREFECT_HOME:-${DICVD_STORE:-$PWD/dicvd-store}/.prefect}
export PREFECT_SERVER_ANALYTICS_ENABLED=false DO_NOT_TRACK=1
export PREFECT_API_URL=${PREFECT_API_URL:-http://127.0.0.1:4200/api}
mkdir -p "$PREFECT_HOME"
case "${1:-}" in
  start)
    "$VENV/bin/prefect" server start --host 127.0.0.1 --port 4200 >"$PREFECT_HOME/server.log" 2>&1 &
    echo $! >"$PREFECT_HOME/dicvd-server.pid"
    for _ in $(seq 120); do curl -sf "$PREFECT_API_URL/health" >/dev/null && break; sleep 1; done
    "$VENV/bin/prefect" work-pool create dicvd-local --type process >/dev/null 2>&1 || true
    "$VENV/bin/prefect" worker start --pool dicvd-local >"$PREFECT_HOME/worker.log" 2>&1 &
    echo $! >"$PREFECT_HOME/dicvd-worker.pid"
    echo "server $PREFECT_API_URL (pid $(cat "$PREFECT_HOME/dicvd-server.pid")), worker pid $(cat "$PREFECT_HOME/dicvd-worker.pid")"
    ;;
  stop)
    for f in "$PREFECT_HOME"/dicvd-worker.pid "$PREFECT_HOME"/dicvd-server.pid; do
      [ -f "$f" ] && kill "$(cat "$f")" 2>/dev/null || true
      rm -f "$f"
    done
    ;;
  *) echo "usage: $0 start|stop" >&2; exit 2 ;;
esac
