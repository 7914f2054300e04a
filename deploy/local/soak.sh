#!/usr/bin/env bash
# The soak benchmark (not in CI): a learner with N actor processes for a
# fixed time, then SIGINT; reports the learner's peak memory, the errors and
# warnings logged, and the throughput, as BENCHMARKS.md quotes them.
#
#   deploy/local/soak.sh [ACTORS=16] [SECONDS=600] [TRANSPORT=shm] [RUN_DIR]
set -euo pipefail
actors=${1:-16}
secs=${2:-600}
transport=${3:-shm}
here=$(cd "$(dirname "$0")/../.." && pwd)
run_dir=${4:-$(mktemp -d)/soak}
sweep=${SWEEP:-$(command -v sweep || echo "$here/target/release/sweep")}
[ -x "$sweep" ] || { echo "$0: build first: cargo build --release --bin sweep" >&2; exit 69; }
mkdir -p "$(dirname "$run_dir")"
log=$(dirname "$run_dir")/soak.log
# Episodes enough never to finish: the run is stopped by time.
NO_COLOR=1 RUST_LOG=warn "$sweep" train --preset paper --episodes 100000000 --actors "$actors" \
    --transport "$transport" --run-dir "$run_dir" 2>"$log" &
pid=$!
# Whatever ends this script, the learner it started stops with it.
trap 'kill -INT "$pid" 2>/dev/null || true' EXIT
peak=0
start=$(date +%s)
actor_peak=0
while [ $(( $(date +%s) - start )) -lt "$secs" ] && kill -0 "$pid" 2>/dev/null; do
    hwm=$(awk '/VmHWM/ {print $2}' "/proc/$pid/status" 2>/dev/null || echo 0)
    [ "${hwm:-0}" -gt "$peak" ] && peak=$hwm
    # pgrep fails while there is no actor yet: that is a count of 0.
    n=$({ pgrep -P "$pid" || true; } | wc -l)
    [ "$n" -gt "$actor_peak" ] && actor_peak=$n
    sleep 2
done
kill -INT "$pid" 2>/dev/null || true
wait "$pid" || true
elapsed=$(( $(date +%s) - start ))
python3 - "$run_dir" "$log" "$peak" "$elapsed" "$actors" "$actor_peak" "$transport" <<'PY'
import json, sys
run, log, peak_kib, elapsed, actors, seen, transport = sys.argv[1:]
lines = [json.loads(l) for l in open(f"{run}/metrics.jsonl") if l.strip()]
episodes = [l for l in lines if l["kind"] == "episode"]
train = [l for l in lines if l["kind"] == "train"]
acc = [l for l in lines if l["kind"] == "actors"][-1]["actors"]
received = sum(a["received"] for a in acc)
inserted = sum(a["inserted"] for a in acc)
dropped = {}
for a in acc:
    for k, v in a["dropped"].items():
        dropped[k] = dropped.get(k, 0) + v
logged = open(log).read().splitlines()
bad = [l for l in logged if " ERROR " in l or " WARN " in l or "warning:" in l or "error:" in l or "panicked" in l]
secs = max(float(elapsed), 1.0)
print(f"soak: {actors} actor processes over {transport} for {elapsed} s (at most {seen} running at once)")
print(f"  learner peak RSS: {int(peak_kib) / 1024:.0f} MiB")
print(f"  episodes: {len(episodes)} ({len(episodes) / secs:.1f}/s); transitions received {received}, inserted {inserted} ({inserted / secs:,.0f}/s)")
print(f"  updates: {train[-1]['updates'] if train else 0} ({(train[-1]['updates'] if train else 0) / secs:,.0f}/s)")
print(f"  dropped: {dropped or 'none'}")
print(f"  errors and warnings logged: {len(bad)}")
for l in bad[:10]:
    print("    " + l)
PY
