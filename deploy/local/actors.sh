#!/usr/bin/env bash
# Starts N actor processes on this host for a learner here or elsewhere, and
# stops them all on Ctrl-C / SIGTERM. Each actor reconnects on its own when
# the learner restarts or the link drops.
#
#   deploy/local/actors.sh URL N [sweep actor flags ...]
#   deploy/local/actors.sh https://learner.example:50051 16 --tls-ca certs/ca.pem --token-file certs/token
#
# SWEEP (default: sweep on PATH, else target/release/sweep) picks the binary;
# logs go to ${LOG_DIR:-actor-logs}/actor-K.log. Each actor is named
# HOST-K, so the flags must not hold --name.
set -euo pipefail
if [ $# -lt 2 ]; then
    echo "usage: $0 URL N [sweep actor flags ...]" >&2
    exit 64
fi
url=$1
n=$2
shift 2
# `for k in $(seq ...)` would start none, and say it started them, for "abc".
if ! [[ $n =~ ^[0-9]+$ ]] || [ "$n" -lt 1 ]; then
    echo "$0: N must be a whole number of actors, 1 or more, not '$n'" >&2
    exit 64
fi
for a in "$@"; do
    case $a in
    --name | --name=*)
        echo "$0: each actor is named HOST-K; leave out --name" >&2
        exit 64
        ;;
    esac
done
here=$(cd "$(dirname "$0")/../.." && pwd)
sweep=${SWEEP:-$(command -v sweep || echo "$here/target/release/sweep")}
[ -x "$sweep" ] || { echo "$0: no sweep binary at $sweep (cargo build --release first)" >&2; exit 69; }
log_dir=${LOG_DIR:-actor-logs}
mkdir -p "$log_dir"
pids=()
stop() {
    trap - INT TERM
    kill -TERM "${pids[@]}" 2>/dev/null || true
    wait "${pids[@]}" 2>/dev/null || true
}
trap 'stop; exit 130' INT
trap 'stop; exit 143' TERM
for k in $(seq 1 "$n"); do
    "$sweep" actor --learner "$url" --name "$(hostname)-$k" "$@" \
        >"$log_dir/actor-$k.log" 2>&1 &
    pids+=($!)
done
echo "started $n actors for $url (logs in $log_dir/)" >&2
status=0
for p in "${pids[@]}"; do
    wait "$p" || status=$?
done
exit "$status"
