#!/usr/bin/env bash
# BENCHMARKS.md §2–§7: the serving figures, every comparison measured side by side in one run.
# Starts `lanet serve` (loopback, ports 50071/9171) once per server configuration, drives it with
# `lanet loadtest` on the recorded real and synthetic scenes of tests/data/recorded, and prints one
# table per section. Raw reports (JSON) go to $OUT.
#
#   cargo build --release && benches/serving.sh              # about 12 minutes with the defaults
#   MODEL=models/lanet-small DURATION=10s WARMUP=3s benches/serving.sh
#   ROUNDS=4 SECTIONS=2 CONCURRENCY="8 32" DURATION=6s WARMUP=2s benches/serving.sh  # ~8 minutes
#
# This machine's speed drifts by ±10–15 % from one window to the next (BENCHMARKS.md §2–7i), so one
# window per engine cannot tell engines a few per cent apart. With ROUNDS > 1, §2 runs every engine
# once per round, in turn, each on a fresh server, and ends with the default's throughput against
# each other engine's in the same round, per round and as a geometric mean. SECTIONS picks the
# sections to run (§7 reports what §2 measured).
#
# Server and client share the machine. The server runs its default engine (one single-threaded model
# worker per core, a lone batch on every core) unless a row says otherwise; §2 and §3 compare it with
# one worker of two threads (the engine before model workers), one worker of one thread (§2), with
# batching off (§2) and with lone batches off (§3), interleaved per concurrency or rate; §4 with lone
# batches off and the map cache off. Overhead % = (prepare + queue) / client end-to-end mean.
set -euo pipefail
cd "$(dirname "$0")/.."

LANET=${LANET:-./target/release/lanet}
MODEL=${MODEL:-models/lanet-small}
SCENES=${SCENES:-tests/data/recorded}
DURATION=${DURATION:-10s}
WARMUP=${WARMUP:-3s}
OUT=${OUT:-target/bench-serving}
CONCURRENCY=${CONCURRENCY:-"1 8 32 64"}
RATES=${RATES:-"10 20"}
THETAS=${THETAS:-"0.5 0.6 0.7 0.8"}
ROUNDS=${ROUNDS:-1}
SECTIONS=${SECTIONS:-"2 3 4 5 6 7"}
# What `lanet bench` and the tests use; `lanet serve` sets its own from --threads.
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2}
ADDR=127.0.0.1:50071
METRICS=127.0.0.1:9171
mkdir -p "$OUT"

server_pid=""
stop_server() {
  if [ -n "$server_pid" ]; then
    kill "$server_pid" 2>/dev/null || true
    wait "$server_pid" 2>/dev/null || true
    server_pid=""
  fi
}
trap stop_server EXIT

# start_server NAME [serve flags…]: starts it and waits until it answers.
start_server() {
  local name=$1
  shift
  stop_server
  "$LANET" serve --model "$MODEL" --addr "$ADDR" --metrics-addr "$METRICS" "$@" \
    > "$OUT/server-$name.log" 2>&1 &
  server_pid=$!
  for _ in $(seq 1 100); do
    if "$LANET" health --addr "http://$ADDR" > /dev/null 2>&1; then
      return 0
    fi
    sleep 0.2
  done
  echo "serving bench: the server ($name) did not come up; see $OUT/server-$name.log" >&2
  exit 1
}

rss_kib() { awk -v k="$2" '$1 == k":" { print $2 }' "/proc/$1/status"; }

# load NAME [loadtest flags…]: one loadtest run; its JSON report is $OUT/NAME.json.
load() {
  local name=$1
  shift
  "$LANET" loadtest --addr "http://$ADDR" --metrics-url "http://$METRICS/metrics" \
    --scenes "$SCENES" --duration "$DURATION" --warmup "$WARMUP" --json-out "$OUT/$name.json" "$@" \
    > "$OUT/$name.txt" 2> /dev/null || true  # a run whose every request failed still has its report
}

# row FILE LABEL FIELDS…: prints `| LABEL | a | b | … |` from a report (python3, standard library).
row() {
  python3 - "$@" <<'EOF'
import json, sys
path, label, fields = sys.argv[1], sys.argv[2], sys.argv[3:]
r = json.load(open(path))
s = r.get("server") or {}
lat = r["latency_ms"]
def f(v, d=1):
    return "n/a" if v is None else f"{v:.{d}f}"
pruned = s.get("caip_pruned_fraction")
vals = {
    "rate": f(r["scenes_per_s"], 2), "agents": f(r["agents_per_s"], 0),
    "p50": f(lat["p50"]), "p90": f(lat["p90"]), "p99": f(lat["p99"]), "max": f(lat["max"]),
    "mean": f(lat["mean"]),
    "errors": str(sum(r["errors"].values())), "behind": str(r.get("behind_schedule", 0)),
    "batch": f(s.get("mean_batch_scenes"), 2), "queue": f(s.get("mean_queue_wait_ms")),
    "prepare": f(s.get("mean_prepare_ms")), "model": f(s.get("mean_model_ms")),
    "server": f(s.get("mean_server_latency_ms")),
    "kept": f(None if pruned is None else 1 - pruned, 3),
    "hit": f(s.get("map_cache_hit_rate"), 3),
    # Serving overhead: the server's prepare and queue time per scene against the client's mean.
    "overhead": f(None if s.get("mean_prepare_ms") is None or s.get("mean_queue_wait_ms") is None
                  else 100 * (s["mean_prepare_ms"] + s["mean_queue_wait_ms"]) / lat["mean"]),
}
print("| " + " | ".join([label] + [vals[k] for k in fields]) + " |")
EOF
}

echo "# lanet serving benchmarks — $(date -u +%FT%TZ), model $MODEL, $(nproc) cores, load $(cut -d' ' -f1-3 /proc/loadavg)"
echo "# loadtest: $DURATION measured after $WARMUP warm-up, scenes from $SCENES"

# The engines compared in §2 and §3: name, then `lanet serve` flags.
engine_flags() {
  case $1 in
    workers) echo "" ;;                                            # default: a worker per core, 1 thread
    one-worker) echo "--workers 1 --threads 2" ;;
    one-thread) echo "--workers 1 --threads 1 --lone-threads 1" ;;   # the baseline of "× one worker"
    unbatched) echo "--max-batch-scenes 1" ;;
    no-lone) echo "--lone-threads 1" ;;                            # a lone batch on its worker's thread
  esac
}
engine_label() {
  case $1 in
    workers) echo "$(nproc) workers × 1 thread (default)" ;;
    one-worker) echo "1 worker × 2 threads" ;;
    one-thread) echo "1 worker × 1 thread" ;;
    unbatched) echo "$(nproc) workers, batching off (max 1)" ;;
    no-lone) echo "$(nproc) workers × 1 thread, lone batches off" ;;
  esac
}

section() { [[ " $SECTIONS " == *" $1 "* ]]; }

if section 2; then
echo
echo "## 2. Workers and batching: closed loop, throughput and latency vs concurrency (interleaved)"
echo "| engine | clients | round | scenes/s | agents/s | p50 ms | p99 ms | mean batch | queue ms | forward ms | errors | load |"
echo "|---|---|---|---|---|---|---|---|---|---|---|---|"
heavy_hwm=0
for c in $CONCURRENCY; do
  for round in $(seq "$ROUNDS"); do
    for e in workers one-worker one-thread unbatched; do
      name="$e-c$c-r$round"
      # shellcheck disable=SC2046
      start_server "$name" $(engine_flags "$e")
      [ -n "${idle_rss:-}" ] || idle_rss=$(rss_kib "$server_pid" VmRSS)
      load "$name" -c "$c"
      hwm=$(rss_kib "$server_pid" VmHWM)
      [ "$e" != workers ] || [ "$hwm" -le "$heavy_hwm" ] || heavy_hwm=$hwm
      row "$OUT/$name.json" "$(engine_label "$e") | $c | $round" rate agents p50 p99 batch queue model errors | sed "s/ |\$/ | $(cut -d' ' -f1 /proc/loadavg) |/"
    done
  done
done

if [ "$ROUNDS" -gt 1 ]; then
  echo
  echo "### 2, paired: the default's scenes/s over each engine's in the same round"
  echo "| clients | default over | per round | geometric mean | min | max |"
  echo "|---|---|---|---|---|---|"
  python3 - "$OUT" "$ROUNDS" $CONCURRENCY <<'EOF'
import json, math, sys
out, rounds, clients = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
rate = lambda e, c, r: json.load(open(f"{out}/{e}-c{c}-r{r}.json"))["scenes_per_s"]
for c in clients:
    for e, label in [("unbatched", "batching off"), ("one-thread", "1 worker × 1 thread"),
                     ("one-worker", "1 worker × 2 threads")]:
        ratios = [rate("workers", c, r) / max(rate(e, c, r), 1e-9) for r in range(1, rounds + 1)]
        geo = math.exp(sum(math.log(max(x, 1e-9)) for x in ratios) / len(ratios))
        per = " ".join(f"{x:.3f}" for x in ratios)
        print(f"| {c} | {label} | {per} | **{geo:.3f}** | {min(ratios):.3f} | {max(ratios):.3f} |")
EOF
fi
fi

if section 3; then
echo
echo "## 3. Latency under load: open loop (64 clients) at fixed rates (interleaved)"
echo "| engine | target scenes/s | achieved | p50 ms | p90 ms | p99 ms | max ms | not sent in time | mean batch | errors |"
echo "|---|---|---|---|---|---|---|---|---|---|"
for r in $RATES; do
  for e in workers no-lone one-worker; do
    # shellcheck disable=SC2046
    start_server "$e-rate-$r" $(engine_flags "$e")
    load "$e-rate-$r" -c 64 --rate "$r"
    row "$OUT/$e-rate-$r.json" "$(engine_label "$e") | $r" rate p50 p90 p99 max behind batch errors
  done
done

fi

if section 4; then
echo
echo "## 4. Serving overhead at low load: one client, closed loop"
echo "| server | end-to-end mean ms | p50 ms | server-side mean ms | prepare ms | queue ms | forward ms | overhead % |"
echo "|---|---|---|---|---|---|---|---|"
# Default (map graphs and encodings kept per map: the recorded scenes repeat their maps), lone
# batches off, and nothing kept per map (every scene builds its whole graph and encodes its map).
start_server overhead
load overhead -c 1
row "$OUT/overhead.json" "default" mean p50 server prepare queue model overhead
start_server overhead-no-lone --lone-threads 1
load overhead-no-lone -c 1
row "$OUT/overhead-no-lone.json" "lone batches off" mean p50 server prepare queue model overhead
start_server overhead-no-cache --map-cache-capacity 0
load overhead-no-cache -c 1
row "$OUT/overhead-no-cache.json" "map cache off (capacity 0)" mean p50 server prepare queue model overhead

fi

if section 5; then
echo
echo "## 5. CAIP: one client, closed loop, thresholds replaced at load time"
echo "| θ | kept edges | end-to-end p50 ms | p99 ms | forward ms | scenes/s |"
echo "|---|---|---|---|---|---|"
for t in learned $THETAS 2.0; do
  if [ "$t" = learned ]; then start_server "caip-$t"; else start_server "caip-$t" --caip-theta "$t"; fi
  load "caip-$t" -c 1
  row "$OUT/caip-$t.json" "$t" kept p50 p99 model rate
done

fi

if section 6; then
echo
echo "## 6. Map cache: 4 streaming clients (PutMap once, then ticks), closed loop"
echo "| map cache | scenes/s | p50 ms | p99 ms | hit rate | forward ms |"
echo "|---|---|---|---|---|---|"
start_server cache-on
load cache-on -c 4 --stream --tick-hz 0
row "$OUT/cache-on.json" "on (64 maps)" rate p50 p99 hit model
start_server cache-off --map-cache-capacity 0
load cache-off -c 4 --stream --tick-hz 0
row "$OUT/cache-off.json" "off (capacity 0)" rate p50 p99 hit model
stop_server

fi

if section 7 && section 2; then
echo
echo "## 7. Memory (server RSS, KiB)"
echo "| state | KiB |"
echo "|---|---|"
echo "| idle, after start-up | $idle_rss |"
echo "| peak of the default engine over §2 (up to ${CONCURRENCY##* } clients) | $heavy_hwm |"
fi
