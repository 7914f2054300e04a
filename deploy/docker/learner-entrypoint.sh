#!/bin/sh
# Starts `sweep learner` on RUN_DIR, continuing the run there if it has a
# resume state (the pod was restarted, or the node died), and otherwise
# starting it from the configuration; a finished run's final policy is
# served instead (`sweep serve`, same flags). The flags must be ones that
# `learner` and `serve` share: --listen, --tls-cert, --tls-key, --token-file. A run that died before it saved its
# first state (while it checked its untrained network) left nothing to resume
# from: it is moved aside (kept, for a look) and started again. A second
# learner on a run directory in use is refused (exit 75).
#
#   sweep-learner-entrypoint RUN_DIR CONFIG [sweep learner flags ...]
set -eu
run_dir=$1
config=$2
shift 2
if [ -d "$run_dir/checkpoints/final" ]; then
    # The run is over. Rather than train again (or crash-loop under a
    # StatefulSet), serve its final policy on the same address and TLS.
    echo "sweep-learner-entrypoint: $run_dir is finished; serving checkpoints/final" >&2
    exec sweep serve --checkpoint "$run_dir/checkpoints/final" "$@"
fi
if [ -f "$run_dir/checkpoints/resume.state" ]; then
    exec sweep learner --resume --run-dir "$run_dir" "$@"
fi
if [ -f "$run_dir/config.toml" ]; then
    # Not while a learner still trains it (it holds run.lock): moved from
    # under it, the run would be two.
    if ! flock -n "$run_dir/run.lock" true; then
        echo "sweep-learner-entrypoint: $run_dir is in use by another learner" >&2
        exit 75
    fi
    # Flags the new run would refuse leave the old one where it is.
    sweep learner --dry-run --config "$config" --run-dir "$run_dir" "$@" >/dev/null
    # Never into an earlier aside of the same second (mv would nest it).
    base="$run_dir.unresumable-$(date +%Y%m%dT%H%M%S)"
    aside=$base
    k=1
    while [ -e "$aside" ]; do
        k=$((k + 1))
        aside="$base-$k"
    done
    echo "sweep-learner-entrypoint: $run_dir has no resume state; moving it to $aside" >&2
    mv "$run_dir" "$aside"
fi
exec sweep learner --config "$config" --run-dir "$run_dir" "$@"
