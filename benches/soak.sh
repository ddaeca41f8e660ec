#!/usr/bin/env bash
# Soak: one server, 32 closed-loop clients on the recorded workload for MINUTES minutes (default 10),
# measured minute by minute: throughput and latency (`lanet loadtest`, one 60 s window per minute on
# the same server), the server's resident memory, threads and page faults (/proc), and its queue,
# held scenes and map store (/metrics). BENCHMARKS.md, "Soak".
# Env: LANET (binary, default target/release/lanet), MODEL (default models/lanet-small), MINUTES,
# CLIENTS (default 32), SERVE_ARGS (extra `lanet serve` flags), OUT (default target/bench-soak).
# Loopback only; the server is stopped at the end.
set -euo pipefail
cd "$(dirname "$0")/.."
LANET=${LANET:-target/release/lanet}
MODEL=${MODEL:-models/lanet-small}
MINUTES=${MINUTES:-10}
CLIENTS=${CLIENTS:-32}
OUT=${OUT:-target/bench-soak}
mkdir -p "$OUT"
ADDR=127.0.0.1:50181
METRICS=127.0.0.1:9281
"$LANET" serve --model "$MODEL" --addr "$ADDR" --metrics-addr "$METRICS" --drain-grace 0s ${SERVE_ARGS:-} \
  >"$OUT/serve.log" 2>&1 &
PID=$!
trap 'kill -TERM $PID 2>/dev/null || true' EXIT
for _ in $(seq 120); do "$LANET" health --addr "$ADDR" >/dev/null 2>&1 && break; sleep 0.5; done
status() { awk -v k="$1" '$1 == k":" {print $2}' /proc/$PID/status; }
metric() { curl -s "http://$METRICS/metrics" | awk -v m="$1" '$1 == m {print $2}'; }
echo "load average at the start: $(cut -d' ' -f1-3 /proc/loadavg)"
echo "| minute | scenes/s | p50 ms | p99 ms | prepare ms | errors | RSS MiB | RssAnon MiB | threads | minor faults | held scenes | queue depth | map store MiB | load avg |"
echo "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
for m in $(seq "$MINUTES"); do
  warm=0s; [ "$m" = 1 ] && warm=5s
  "$LANET" loadtest --addr "http://$ADDR" --metrics-url "http://$METRICS/metrics" --scenes tests/data/recorded \
    -c "$CLIENTS" --duration 60s --warmup "$warm" --json-out "$OUT/minute-$m.json" >/dev/null 2>&1
  read -r tput p50 p99 prep errs < <(python3 -c "
import json,sys; r=json.load(open(sys.argv[1])); p=(r.get('server') or {}).get('mean_prepare_ms')
print(round(r['scenes_per_s'],2), round(r['latency_ms']['p50'],1), round(r['latency_ms']['p99'],1),
      'n/a' if p is None else round(p,2), sum(r['errors'].values()))" "$OUT/minute-$m.json")
  rss=$(( $(status VmRSS) / 1024 )); anon=$(( $(status RssAnon) / 1024 )); threads=$(status Threads)
  faults=$(awk '{print $10}' /proc/$PID/stat)
  store=$(metric lanet_map_store_bytes); store=$(python3 -c "print(round(float('${store:-0}')/2**20,1))")
  echo "| $m | $tput | $p50 | $p99 | $prep | $errs | $rss | $anon | $threads | $faults | $(metric lanet_held_scenes) | $(metric lanet_queue_depth) | $store | $(cut -d' ' -f1 /proc/loadavg) |"
done
kill -TERM $PID; wait $PID || true
trap - EXIT
