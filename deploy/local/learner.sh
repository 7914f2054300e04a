#!/usr/bin/env bash
# Runs a learner for actors on other hosts: listening on ADDR with TLS and a
# shared token from CERT_DIR (made once by make-certs.sh), continuing RUN_DIR
# if it holds a run that can be resumed.
#
#   deploy/local/make-certs.sh certs learner.example 10.0.0.5
#   deploy/local/learner.sh 0.0.0.0:50051 certs runs/big [sweep learner flags ...]
set -euo pipefail
if [ $# -lt 3 ]; then
    echo "usage: $0 ADDR CERT_DIR RUN_DIR [sweep learner flags ...]" >&2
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
if [ -f "$run_dir/checkpoints/resume.state" ]; then
    exec "$sweep" learner --resume --run-dir "$run_dir" "${tls[@]}" "$@"
fi
exec "$sweep" learner --run-dir "$run_dir" "${tls[@]}" "$@"
