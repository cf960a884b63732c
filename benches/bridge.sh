#!/usr/bin/env bash
# The bridge's figures (docs/measurements/2026-12-15-bridge.md): 100 remote gain pushes through
# `obsloop bridge` into a 1 kHz run (publish -> first control with the set, as the controller
# measures it), then the loop's e2e without and with a bridge and a remote `watch`, alternated
# twice. One host, Zenoh over 127.0.0.1. Usage: benches/bridge.sh [OUT_DIR]
# (after `cargo build --release`; cyclictest from rt-tests is run before, when installed).
set -u
B="$(cd "$(dirname "$0")/.." && pwd)/target/release/obsloop"
D="${1:-/tmp/obsloop-bridge-bench}"
mkdir -p "$D" && cd "$D"
printf '[peers]\nws = "d29ya3N0YXRpb24ta2V5LTAxMjM0NTY3ODlhYmNkZWY="\n' > keys.toml
for i in 0 1; do
  printf '[gains]\nk1 = [0.4%s, 0.2]\nk2 = [1.0, 1.0]\nk3 = [1.0, 1.0]\nk4 = [0.5, 0.5]\n' "$i" > g$i.toml
done
command -v cyclictest >/dev/null && cyclictest -m -p80 -i1000 -D10 -q -a1 | tail -1
$B run --run-id bench-push --duration 90 --json --out "$D/push" > push.json 2>/dev/null &
RUN=$!
sleep 2
$B bridge --run-id bench-push --zenoh-listen tcp/127.0.0.1:17447 --accept keys.toml > /dev/null 2>&1 &
sleep 1
: > pushes.txt
for i in $(seq 1 100); do
  $B gains push --run-id bench-push --zenoh tcp/127.0.0.1:17447 --peer ws --key-file keys.toml \
    g$((i % 2)).toml >> pushes.txt 2>&1
done
wait $RUN
for k in 1 2; do
  $B run --run-id bench-plain$k --duration 20 --json --out "$D/plain$k" > plain$k.json 2>/dev/null
  $B run --run-id bench-br$k --duration 20 --json --out "$D/br$k" > br$k.json 2>/dev/null &
  R=$!
  sleep 1.5
  $B bridge --run-id bench-br$k --zenoh-listen tcp/127.0.0.1:1745$k > /dev/null 2>&1 &
  $B watch --run-id bench-br$k --zenoh tcp/127.0.0.1:1745$k --duration 19 > /dev/null 2>&1 &
  wait $R
  sleep 1
done
python3 - "$D" <<'PY'
import json, re, sys
d = sys.argv[1] + "/"
lat = sorted(float(x) for x in re.findall(r"\(([\d.]+) µs after publication", open(d + "pushes.txt").read()))
q = lambda p: lat[min(len(lat) - 1, int(round(p * (len(lat) - 1))))] / 1000
print(f"{len(lat)} pushes in effect; publish -> effect ms: p50 {q(.5):.2f} p90 {q(.9):.2f} p99 {q(.99):.2f} max {lat[-1]/1000:.2f}")
for n in ["plain1", "br1", "plain2", "br2"]:
    e = json.load(open(d + n + ".json"))["latency_us"]["e2e"]
    print(f"{n:7} e2e µs p50 {e['p50']:.1f} p99 {e['p99']:.1f} p99.9 {e['p999']:.1f} max {e['max']:.0f}")
PY
