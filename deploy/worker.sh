#!/usr/bin/env bash
# A local Prefect server and a process worker for dicvd deployments, all on 127.0.0.1, offline.
#   deploy/worker.sh start          starts server + worker, each in its own process group; their PIDs go to
#                                   $PREFECT_HOME/dicvd-server.pid and dicvd-worker.pid
#   eval "$(deploy/worker.sh env)"  sets what the prefect CLI needs to use that server and stay offline:
#                                   PREFECT_API_URL, PREFECT_HOME, DO_NOT_TRACK=1, analytics off, DICVD_REPO
#   deploy/worker.sh stop           stops exactly those process groups (worker first): SIGTERM, SIGKILL after
#                                   $DICVD_STOP_GRACE_S (20 s), waits until each has ended, then removes its pid file
# Settings: DICVD_STORE (PREFECT_HOME defaults to $DICVD_STORE/.prefect), DICVD_PREFECT_PORT (4200), VENV (.venv).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PORT=${DICVD_PREFECT_PORT:-4200}
GRACE_S=${DICVD_STOP_GRACE_S:-20}
export DICVD_REPO=${DICVD_REPO:-$PWD}
export PREFECT_HOME=${PREFECT_HOME:-${DICVD_STORE:-$PWD/dicvd-store}/.prefect}
export PREFECT_API_URL=http://127.0.0.1:$PORT/api
# no telemetry from the server (analytics) nor from the client (DO_NOT_TRACK): nothing leaves the machine
export PREFECT_SERVER_ANALYTICS_ENABLED=false DO_NOT_TRACK=1

alive() {   # the process exists and is not a zombie
  [ -n "$1" ] && kill -0 "$1" 2>/dev/null || return 1
  [ -r "/proc/$1/stat" ] || return 0
  [ "$(sed 's/^.*) //' "/proc/$1/stat" | cut -d' ' -f1)" != Z ]
}

ours() {    # the PID in the file is still the prefect process we started (not a reused PID)
  [ -r "/proc/$1/cmdline" ] || return 0
  tr '\0' ' ' <"/proc/$1/cmdline" | grep -q prefect
}

wait_gone() {   # wait_gone PID SECONDS: 0 when the process has ended in time
  local i
  for ((i = 0; i < $2 * 10; i++)); do alive "$1" || return 0; sleep 0.1; done
  ! alive "$1"
}

stop_one() {    # stop_one NAME PIDFILE
  local pid
  [ -f "$2" ] || { echo "$1: not running (no $2)"; return 0; }
  pid=$(cat "$2")
  if ! alive "$pid" || ! ours "$pid"; then
    echo "$1: pid $pid had already ended"; rm -f "$2"; return 0
  fi
  kill -TERM -- "-$pid" 2>/dev/null || kill -TERM "$pid" 2>/dev/null || true   # its group: flow runs too
  if ! wait_gone "$pid" "$GRACE_S"; then
    echo "$1: pid $pid still running ${GRACE_S} s after SIGTERM; sending SIGKILL"
    kill -KILL -- "-$pid" 2>/dev/null || kill -KILL "$pid" 2>/dev/null || true
    if ! wait_gone "$pid" 10; then
      echo "$1: pid $pid did not end; $2 kept" >&2; return 1
    fi
  fi
  rm -f "$2"
  echo "$1: pid $pid stopped"
}

mkdir -p "$PREFECT_HOME"
SERVER_PID="$PREFECT_HOME/dicvd-server.pid" WORKER_PID="$PREFECT_HOME/dicvd-worker.pid"
case "${1:-}" in
  start)
    for f in "$SERVER_PID" "$WORKER_PID"; do
      if [ -f "$f" ] && alive "$(cat "$f")" && ours "$(cat "$f")"; then
        echo "already running (pid $(cat "$f") in $f); deploy/worker.sh stop first" >&2; exit 1
      fi
    done
    setsid "$VENV/bin/prefect" server start --host 127.0.0.1 --port "$PORT" >"$PREFECT_HOME/server.log" 2>&1 \
      </dev/null &
    echo $! >"$SERVER_PID"
    up=
    for _ in $(seq 120); do
      curl -sf "$PREFECT_API_URL/health" >/dev/null && { up=1; break; }
      alive "$(cat "$SERVER_PID")" || break
      sleep 1
    done
    [ -n "$up" ] || { echo "the Prefect server did not come up; see $PREFECT_HOME/server.log" >&2; exit 1; }
    "$VENV/bin/prefect" work-pool create dicvd-local --type process >/dev/null 2>&1 || true
    setsid "$VENV/bin/prefect" worker start --pool dicvd-local >"$PREFECT_HOME/worker.log" 2>&1 </dev/null &
    echo $! >"$WORKER_PID"
    echo "server $PREFECT_API_URL (pid $(cat "$SERVER_PID")), worker pid $(cat "$WORKER_PID")"
    echo "next: eval \"\$($0 env)\"   (then prefect deploy / prefect deployment run use this server, offline)"
    ;;
  env)
    for k in PREFECT_API_URL PREFECT_HOME PREFECT_SERVER_ANALYTICS_ENABLED DO_NOT_TRACK DICVD_REPO; do
      printf 'export %s=%q\n' "$k" "${!k}"
    done
    ;;
  stop)
    rc=0
    stop_one worker "$WORKER_PID" || rc=1
    stop_one server "$SERVER_PID" || rc=1
    exit $rc
    ;;
  *) echo "usage: $0 start|env|stop" >&2; exit 2 ;;
esac
