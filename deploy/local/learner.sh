#!/usr/bin/env bash
# Runs a learner for actors on other hosts: listening on ADDR with TLS and a
# shared token from CERT_DIR (made once by make-certs.sh). If RUN_DIR holds a
# finished run, it says so and stops; if it holds a run with a resume state,
# it continues it (the extra flags are then ignored:
# a resumed run keeps its configuration); a run that left no resume state is
# moved aside (once `sweep learner --dry-run` accepts the flags) and started
# again; otherwise a new run starts with the flags.
#
#   deploy/local/make-certs.sh certs learner.example 10.0.0.5
#   deploy/local/learner.sh 0.0.0.0:50051 certs runs/big [flags for a new run ...]
set -euo pipefail
if [ $# -lt 3 ]; then
    echo "usage: $0 ADDR CERT_DIR RUN_DIR [sweep learner flags for a new run ...]" >&2
    exit 64
fi
addr=$1
certs=$2
run_dir=$3
shift 3
here=$(cd "$(dirname "$0")/../.." && pwd)
sweep=${SWEEP:-$(command -v sweep || echo "$here/target/release/sweep")}
[ -x "$sweep" ] || { echo "$0: no sweep binary at $sweep (cargo build --release first)" >&2; exit 69; }
tls=(--listen "$addr" --tls-cert "$certs/server.pem" --tls-key "$certs/server.key" --token-file "$certs/token")
if [ -d "$run_dir/checkpoints/final" ]; then
    # A finished run keeps its resume state too: resuming it would only
    # finish it again.
    echo "$0: $run_dir is finished; serve its policy with: $sweep serve --checkpoint $run_dir/checkpoints/final" >&2
    exit 0
fi
busy() {
    # A learner still trains it (it holds run.lock).
    command -v flock >/dev/null && ! flock -n "$run_dir/run.lock" true
}
if [ -f "$run_dir/checkpoints/resume.state" ]; then
    if busy; then
        echo "$0: $run_dir is in use by another learner" >&2
        exit 75
    fi
    [ $# -eq 0 ] || echo "$0: resuming $run_dir with its saved configuration; ignoring: $*" >&2
    exec "$sweep" learner --resume --run-dir "$run_dir" "${tls[@]}"
fi
if [ -f "$run_dir/config.toml" ]; then
    # Not while a learner still trains it: moved from under it, the run
    # would be two.
    if busy; then
        echo "$0: $run_dir is in use by another learner" >&2
        exit 75
    fi
    # Flags the new run would refuse leave the old one where it is.
    "$sweep" learner --dry-run --run-dir "$run_dir" "${tls[@]}" "$@" >/dev/null
    # Never into an earlier aside of the same second (mv would nest it).
    base="$run_dir.unresumable-$(date +%Y%m%dT%H%M%S)"
    aside=$base
    k=1
    while [ -e "$aside" ]; do
        k=$((k + 1))
        aside="$base-$k"
    done
    echo "$0: $run_dir has no resume state; moving it to $aside" >&2
    mv "$run_dir" "$aside"
fi
exec "$sweep" learner --run-dir "$run_dir" "${tls[@]}" "$@"
