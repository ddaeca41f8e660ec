#!/usr/bin/env bash
# Overload against the unloaded peak, side by side on one server (RELIABILITY.md, "Overload"):
#   1. unloaded peak: 4 closed-loop clients, no deadline;
#   2. open loop at 3 × that peak, 500 ms deadlines;
#   3. 256 closed-loop clients, 500 ms deadlines, backing off after RESOURCE_EXHAUSTED (the default);
#   4. the same clients retrying at once (--backoff 0s), for comparison.
# Env: LANET (binary, default target/release/lanet), MODEL (default models/lanet-small),
# DURATION (default 15s), SERVE_ARGS (extra `lanet serve` flags), OUT (JSON reports, default
# target/bench-overload). Loopback only; the server is stopped at the end.
set -euo pipefail
cd "$(dirname "$0")/.."
LANET=${LANET:-target/release/lanet}
MODEL=${MODEL:-models/lanet-small}
DURATION=${DURATION:-15s}
OUT=${OUT:-target/bench-overload}
mkdir -p "$OUT"
ADDR=127.0.0.1:50171
METRICS=127.0.0.1:9271
"$LANET" serve --model "$MODEL" --addr "$ADDR" --metrics-addr "$METRICS" --drain-grace 0s ${SERVE_ARGS:-} \
  >"$OUT/serve.log" 2>&1 &
PID=$!
trap 'kill -TERM $PID 2>/dev/null || true' EXIT
for _ in $(seq 120); do "$LANET" health --addr "$ADDR" >/dev/null 2>&1 && break; sleep 0.5; done
echo "load average: $(cut -d' ' -f1-3 /proc/loadavg)"
L=("$LANET" loadtest --addr "http://$ADDR" --metrics-url "http://$METRICS/metrics" --synthetic 8 --warmup 2s --duration "$DURATION")
ok_rate() { python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(r['scenes_per_s'])" "$1"; }
run() {
  local name=$1; shift
  echo "== $name: ${*}"
  "${L[@]}" --json-out "$OUT/$name.json" "$@" 2>&1 | grep -E "^(requests|throughput|latency|errors|  )" || true
  grep -E "^(VmRSS|Threads)" /proc/$PID/status | tr '\n' ' '; echo
}
run peak -c 4
PEAK=$(ok_rate "$OUT/peak.json")
RATE=$(python3 -c "print(round(3 * $PEAK, 1))")
run open-3x -c 256 --rate "$RATE" --timeout 500ms
run closed-256 -c 256 --timeout 500ms
run closed-256-no-backoff -c 256 --timeout 500ms --backoff 0s
python3 - "$OUT" "$PEAK" <<'PY'
import json, sys
out, peak = sys.argv[1], float(sys.argv[2])
print(f"\nunloaded peak {peak:.1f} scenes/s")
for name in ["open-3x", "closed-256", "closed-256-no-backoff"]:
    r = json.load(open(f"{out}/{name}.json"))
    ok = r["scenes_per_s"]
    print(f"{name:24s} OK {ok:6.1f} scenes/s = {100 * ok / peak:5.1f} % of the peak; errors {r.get('errors', {})}")
PY
kill -TERM $PID; wait $PID || true
trap - EXIT
