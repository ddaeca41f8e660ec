#!/usr/bin/env bash
# Live check: `lanet serve` and a real Prometheus (Debian package) scraping it with the shipped
# config, on loopback only; a short load with `lanet predict`; then Prometheus's HTTP API must show
# the lanet_ series moving, `promtool check metrics` must accept the live /metrics, and every
# dashboard query must name a live metric and evaluate.
# Usage: tests/deploy/integration.sh PYTHON   (a python with PyYAML; run.sh passes its venv's)
set -euo pipefail
cd "$(dirname "$0")/../.."
python="${1:?usage: integration.sh PYTHON}"
lanet=./target/release/lanet
[ -x "$lanet" ] || { echo "FAIL: $lanet is missing (cargo build --release --locked first)" >&2; exit 1; }

work="$(mktemp -d)"
pids=()
cleanup() {
  for pid in "${pids[@]}"; do kill "$pid" 2>/dev/null || true; done
  for pid in "${pids[@]}"; do wait "$pid" 2>/dev/null || true; done
  rm -rf "$work"
}
trap cleanup EXIT
die() {
  echo "FAIL: $*" >&2
  for log in "$work"/*.log; do [ -f "$log" ] && { echo "--- $log (tail)" >&2; tail -n 20 "$log" >&2; }; done
  exit 1
}

# Free loopback ports chosen by the kernel, so that runs side by side do not collide.
read -r grpc_port metrics_port prom_port < <("$python" - <<'PY'
import socket
socks = [socket.socket() for _ in range(3)]
for s in socks:
    s.bind(("127.0.0.1", 0))
print(*(s.getsockname()[1] for s in socks))
for s in socks:
    s.close()
PY
)
# note TEXT: a progress line with the seconds since the start (CI logs show where time goes).
note() { echo "integration [${SECONDS}s]: $*"; }
grpc="127.0.0.1:$grpc_port"; metrics="127.0.0.1:$metrics_port"; prom="http://127.0.0.1:$prom_port"

# wait_for SECONDS DESCRIPTION COMMAND…: polls COMMAND every 0.25 s until it succeeds.
wait_for() {
  local deadline=$(( $(date +%s) + $1 )) what="$2"; shift 2
  until "$@" > /dev/null 2>&1; do
    [ "$(date +%s)" -lt "$deadline" ] || die "timed out waiting for $what"
    sleep 0.25
  done
}

# The server serves models/lanet-small when it has weights, else random `small` weights (a warning).
# Calls need a bearer token (health is exempt, as probes send none); the clients read it from
# LANET_TOKEN.
token="integration-$(od -An -N16 -tx1 /dev/urandom | tr -d ' \n')"
LANET_AUTH_TOKENS="$token" RUST_LOG=warn "$lanet" serve --addr "$grpc" --metrics-addr "$metrics" \
  > "$work/lanet.log" 2>&1 &
pids+=("$!")
wait_for 90 "lanet health SERVING on $grpc" "$lanet" health --addr "$grpc" --timeout 1s
note "lanet serve SERVING on $grpc, /metrics on $metrics"

curl -sf --max-time 5 "http://$metrics/metrics" > "$work/metrics-before.txt" || die "GET /metrics failed"
promtool check metrics < "$work/metrics-before.txt" || die "promtool check metrics (before the load)"

"$python" tests/deploy/deploy_checks.py local-prom-config "$work/prometheus.yml" "$metrics"
promtool check config "$work/prometheus.yml" > /dev/null || die "promtool check config (local copy)"
prometheus --config.file="$work/prometheus.yml" --storage.tsdb.path="$work/tsdb" \
  --web.listen-address="127.0.0.1:$prom_port" --log.level=warn > "$work/prometheus.log" 2>&1 &
pids+=("$!")
wait_for 30 "Prometheus ready" curl -sf --max-time 2 "$prom/-/ready"

# query EXPR: the scalar value of an instant query (empty result: -1).
query() {
  curl -sf --max-time 5 --get "$prom/api/v1/query" --data-urlencode "query=$1" | "$python" -c '
import json, sys
r = json.load(sys.stdin)["data"]["result"]
print(r[0]["value"][1] if r else -1)'
}
scraped() { [ "$(query 'up{job="lanet"}')" = "1" ]; }
wait_for 30 "Prometheus to scrape lanet" scraped
note "Prometheus on $prom scraping lanet"
before_scenes="$(query 'sum(lanet_scenes_total{code="OK"})')"
before_batches="$(query 'sum(lanet_batches_total)')"
before_latency="$(query 'sum(lanet_request_duration_seconds_count)')"

# A short bounded load: three streams of the same two recorded scenes (one synthetic, one AV2: the
# smallest of each, since the machine may be busy), so the later rounds hit the map cache.
files=(tests/data/recorded/synth-0.pb tests/data/recorded/av2-01844147-17ff-4335-8186-c10c2b989260.pb)
if timeout 60 "$lanet" predict --addr "http://$grpc" "${files[0]}" > /dev/null 2> "$work/unauthenticated.log"; then
  die "lanet predict without a token was served"
fi
grep -qi "bearer token" "$work/unauthenticated.log" || die "lanet predict without a token: not UNAUTHENTICATED"
note "a call without a token: UNAUTHENTICATED"
sent=0
for _ in 1 2 3; do
  LANET_TOKEN="$token" timeout 60 "$lanet" predict --addr "http://$grpc" "${files[@]}" > "$work/predict.out" 2> "$work/predict.log" \
    || die "lanet predict failed"
  sent=$(( sent + ${#files[@]} ))
done

note "load done: $sent scenes"
moved() {
  "$python" -c 'import sys; a, b, n = map(float, sys.argv[1:]); sys.exit(0 if b - a >= n else 1)' \
    "$before_scenes" "$(query 'sum(lanet_scenes_total{code="OK"})')" "$sent"
}
wait_for 30 "Prometheus to see $sent more OK scenes" moved
note "Prometheus saw the load"
after_batches="$(query 'sum(lanet_batches_total)')"
after_latency="$(query 'sum(lanet_request_duration_seconds_count)')"
"$python" -c 'import sys; a, b, c, d = map(float, sys.argv[1:]); sys.exit(0 if b > a and d > c else 1)' \
  "$before_batches" "$after_batches" "$before_latency" "$after_latency" \
  || die "lanet_batches_total ($before_batches -> $after_batches) or request latency count ($before_latency -> $after_latency) did not move"

# Every series name the server exports reached Prometheus.
curl -sf --max-time 5 --get "$prom/api/v1/label/__name__/values" > "$work/names.json" || die "label values query"
"$python" - "$work/names.json" "$work/metrics-before.txt" <<'PY' || die "lanet_ series missing in Prometheus"
import json, sys
stored = {n for n in json.load(open(sys.argv[1]))["data"] if n.startswith("lanet_")}
exported = {l.split("{")[0].split()[0] for l in open(sys.argv[2]) if l.strip() and not l.startswith("#")}
missing = exported - stored
print(f"prometheus: {len(stored)} lanet_ series names stored, {len(exported)} exported")
sys.exit(f"not in Prometheus: {sorted(missing)}" if missing else 0)
PY

curl -sf --max-time 5 "http://$metrics/metrics" > "$work/metrics-after.txt" || die "GET /metrics failed"
promtool check metrics < "$work/metrics-after.txt" || die "promtool check metrics (after the load)"
"$python" tests/deploy/deploy_checks.py dashboard-live "$work/metrics-after.txt" "$prom" \
  || die "dashboard queries against the live server"

echo "integration: $sent scenes sent; OK scenes ${before_scenes} -> $(query 'sum(lanet_scenes_total{code="OK"})'), batches ${before_batches} -> ${after_batches} in Prometheus"
