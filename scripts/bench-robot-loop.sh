#!/usr/bin/env bash
# Loop timing of a robot's bus threads against cyclictest, in the same run: two bus threads
# (one per emulated bus, each a BusGroup of its axes) on the real clock at 1 kHz, with
# cyclictest running alongside at the same interval and priority.
#
#     scripts/bench-robot-loop.sh [PAIRS] [SECONDS]      (default 5 runs of 10 s of each)
#
# The robot is config/sim-robot.toml at 1 kHz without its elbow (sim0: the tandem shoulder,
# 68 % of a 1 Mbit/s bus; sim1: wrist and gripper, 77 %; with the elbow, sim0 would need 100 %
# and the config is refused), on the real clock, every bus thread SCHED_FIFO 80 with memory
# locked. Each run is, twice over:
#   - tandemd --report-timing --run-for SECONDS (its real bus threads; it prints each bus's
#     wake-up lateness), with cyclictest -m -p 80 -i 1000 over the same seconds;
#   - the bus_threads bench (the same groups built the same way, each SYNC stamped as it is sent:
#     how far apart the two buses' SYNCs of one deadline are), with cyclictest alongside.
# Prints every run, then the medians over the runs. Needs root (SCHED_FIFO); installs rt-tests
# for cyclictest if missing.
set -euo pipefail
cd "$(dirname "$0")/.."
pairs=${1:-5}
secs=${2:-10}
if ! command -v cyclictest >/dev/null; then
  apt-get update -qq && apt-get install -y -qq rt-tests >/dev/null
fi
cargo build --release --quiet --bin tandemd
bench=$(cargo bench -p tandem-daemon --bench bus_threads --no-run --message-format=json 2>/dev/null \
  | sed -n 's/.*"executable":"\([^"]*bus_threads[^"]*\)".*/\1/p' | tail -1)
[ -x "$bench" ] || { echo "bench-robot-loop: no bus_threads bench binary" >&2; exit 1; }
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

awk '/^# ---- elbow/ { skip = 1; next } /^# ---- / { skip = 0 } !skip' config/sim-robot.toml \
  | sed -e "s/^period_us = 1200/period_us = 1000/" \
        -e "s|^socket = .*|socket = \"$work/tandemd.sock\"|" \
        -e "/^recording_dir/d" \
        -e 's/^clock = "simulated".*/clock = "realtime"/' > "$work/robot.toml"
printf '\n[realtime]\npriority = 80\nlock_memory = true\nprefault_stack_kib = 256\n' >> "$work/robot.toml"
./target/release/tandemd --config "$work/robot.toml" --check-config

# p50 p99 max (us) from cyclictest's histogram (-h): lines "bucket count".
cyclic_stats() {
  awk '/^[0-9]+[ \t]+[0-9]+/ { n[$1+0] = $2; total += $2 }
       /# Max Latencies/ { max = $4 + 0 }
       END { c = 0; p50 = -1; p99 = -1
             for (b = 0; b <= 100000; b++) { c += n[b]
               if (p50 < 0 && c >= 0.5 * total) p50 = b
               if (p99 < 0 && c >= 0.99 * total) p99 = b }
             print p50, p99, max }'
}
median() { sort -n | awk '{ a[NR] = $1 } END { print a[int((NR + 1) / 2)] }'; }
# "p50 A us, p99 B us, max C us" of a timing line for bus $2
bus_stats() { grep "^timing: bus $2:" "$1" | sed -E 's/.*p50 ([0-9]+) us, p99 ([0-9]+) us, max ([0-9]+) us.*/\1 \2 \3/'; }

: > "$work/rows"
for i in $(seq "$pairs"); do
  for prog in tandemd bench; do
    # cyclictest over the run: bring-up (about 1 s) and the measured seconds.
    cyclictest -m -p 80 -i 1000 -D "$((secs + 2))" -q -h 10000 > "$work/cyc.txt" &
    cpid=$!
    if [ "$prog" = tandemd ]; then
      ./target/release/tandemd --config "$work/robot.toml" --report-timing --run-for "$secs" > "$work/out.txt" 2> "$work/err.txt" || true
    else
      "$bench" --config "$work/robot.toml" --seconds "$secs" > "$work/out.txt" 2> "$work/err.txt" || true
    fi
    wait "$cpid"
    if ! grep -q '^timing: bus sim0:' "$work/out.txt" || ! grep -q '^timing: bus sim1:' "$work/out.txt"; then
      echo "$prog run $i: no timing printed; its last lines:"
      tail -n 5 "$work/err.txt" | sed 's/^/    /'
      continue
    fi
    read -r c50 c99 cmax < <(cyclic_stats < "$work/cyc.txt")
    read -r a50 a99 amax < <(bus_stats "$work/out.txt" sim0)
    read -r b50 b99 bmax < <(bus_stats "$work/out.txt" sim1)
    line="$prog run $i: sim0 p50 $a50 p99 $a99 max $amax | sim1 p50 $b50 p99 $b99 max $bmax | cyclictest p50 $c50 p99 $c99 max $cmax us"
    if [ "$prog" = bench ]; then
      al=$(grep '^align:' "$work/out.txt" | sed -E 's/.*offset p50 (-?[0-9.]+) us; \|offset\| p50 ([0-9.]+) us, p99 ([0-9.]+) us, max ([0-9.]+) us.*/\1 \2 \3 \4/')
      line="$line | SYNC offset sim0-sim1 (p50, |.| p50 p99 max) $al us"
      echo "$prog $a50 $a99 $amax $b50 $b99 $bmax $c50 $c99 $cmax $al" >> "$work/rows"
      grep -E '^(sync|deadlines):' "$work/out.txt" | sed 's/^/    /'
    else
      echo "$prog $a50 $a99 $amax $b50 $b99 $bmax $c50 $c99 $cmax" >> "$work/rows"
    fi
    echo "$line"
  done
done
for prog in tandemd bench; do
  cols="sim0-p50 sim0-p99 sim0-max sim1-p50 sim1-p99 sim1-max cyclictest-p50 cyclictest-p99 cyclictest-max"
  [ "$prog" = bench ] && cols="$cols offset-p50 |offset|-p50 |offset|-p99 |offset|-max"
  out="$prog medians:"
  k=2
  for c in $cols; do
    m=$(awk -v p="$prog" -v k="$k" '$1 == p { print $k }' "$work/rows" | median)
    out="$out $c $m"
    k=$((k + 1))
  done
  echo "$out"
done
