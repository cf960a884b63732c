#!/usr/bin/env bash
# The local push figures (docs/measurements/2026-12-21-push.md): deadline misses and publish ->
# effect latency of `obsloop gains push` into a 1 kHz holonomic run, with 0, 1 and 200 pushes in a
# run, for each build given (so a build before a change and one after run in the same session,
# alternated), with cyclictest beside them. Usage: benches/push.sh [OUT_DIR] [BIN_DIR ...]
# (default BIN_DIR: this checkout's target/release, after `cargo build --release`; each directory
# holds `obsloop` and its services). PUSHES (default "0 1 200"), DURATION (s, default 12) and
# ROUNDS (default 1) override the plan.
set -u
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
D="${1:-/tmp/obsloop-push-bench}"
shift || true
BINS=("$@")
[ ${#BINS[@]} -eq 0 ] && BINS=("$ROOT/target/release")
PUSHES="${PUSHES:-0 1 200}"
DURATION="${DURATION:-12}"
ROUNDS="${ROUNDS:-1}"
mkdir -p "$D" && cd "$D" || exit 1
for i in 0 1; do
  printf '[gains]\nk1 = [0.4%s, 0.2]\nk2 = [1.0, 1.0]\nk3 = [1.0, 1.0]\nk4 = [0.5, 0.5]\n' "$i" > g$i.toml
done
if command -v cyclictest > /dev/null; then
  echo "cyclictest -m -p80 -i1000 -D20 -q -a1:"
  cyclictest -m -p80 -i1000 -D20 -q -a1 | tail -1
fi
: > runs.txt
for r in $(seq 1 "$ROUNDS"); do
  for b in "${!BINS[@]}"; do
    for n in $PUSHES; do
      tag="b$b-n$n-r$r"
      "${BINS[$b]}/obsloop" run --run-id "push-$tag-$$" --duration "$DURATION" --json \
        --out "$D/$tag" > "$tag.json" 2> "$tag.err" &
      RUN=$!
      sleep 1.5
      : > "$tag.pushes"
      for i in $(seq 1 "$n"); do
        "${BINS[$b]}/obsloop" gains push --run-id "push-$tag-$$" g$((i % 2)).toml >> "$tag.pushes" 2>&1
      done
      wait $RUN
      echo "$tag ${BINS[$b]} $n" >> runs.txt
    done
  done
done
python3 - "$D" <<'PY'
import json, re, sys
d = sys.argv[1] + "/"
print(f"{'build':40} {'pushes':>6} {'done':>5} {'misses':>7} {'ticks':>6} {'swaps':>6} "
      f"{'push ms p50':>11} {'max':>7} {'swap hist ms p50':>16} {'max':>7} {'e2e p99 µs':>10}")
for line in open(d + "runs.txt"):
    tag, build, n = line.split()
    s = json.load(open(d + tag + ".json"))
    pushed = open(d + tag + ".pushes").read()
    lat = sorted(float(x) for x in re.findall(r"\(([\d.]+) µs after publication", pushed))
    med = f"{lat[len(lat) // 2] / 1000:.2f}" if lat else "-"
    top = f"{lat[-1] / 1000:.2f}" if lat else "-"
    e2e = s["latency_us"]["e2e"]["p99"]
    sw = s["latency_us"].get("swap", {})
    hist = f"{sw.get('p50', 0) / 1000:>16.2f} {sw.get('max', 0) / 1000:>7.2f}"
    print(f"{build[-40:]:40} {n:>6} {len(lat):>5} {s['deadline_misses']:>7} {s['ticks']:>6} "
          f"{sw.get('count', 0):>6} {med:>11} {top:>7} {hist} {e2e:>10.1f}")
PY
