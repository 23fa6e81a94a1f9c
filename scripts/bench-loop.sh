#!/usr/bin/env bash
# Loop-timing benchmark: tandemd's real control thread on the embedded emulator against
# cyclictest at the same priority and period, interleaved, at 1 kHz and 4 kHz.
#
#     scripts/bench-loop.sh [PAIRS] [SECONDS]      (default 5 pairs of 10 s)
#
# Both run SCHED_FIFO 80 with memory locked; tandemd also prefaults its stack, holds
# /dev/cpu_dma_latency at 0 and sets its timer slack to 1 ns. Prints p50, p99 and max wake-up
# lateness of each run, then the medians of the pairs and their ratios (tandemd / cyclictest).
# Needs root (SCHED_FIFO); installs rt-tests for cyclictest if missing.
set -euo pipefail
cd "$(dirname "$0")/.."
pairs=${1:-5}
secs=${2:-10}
if ! command -v cyclictest >/dev/null; then
  apt-get update -qq && apt-get install -y -qq rt-tests >/dev/null
fi
cargo build --release --quiet --bin tandemd
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

config() { # period_us window_us
  sed -e "s/^period_us = 1000/period_us = $1/" \
      -e "s/^receive_window_us = 600/receive_window_us = $2/" \
      -e "s|^socket = .*|socket = \"$work/tandemd.sock\"|" \
      -e "/^recording_dir/d" \
      -e 's/^clock = "simulated"/clock = "realtime"   # wake-up lateness is measured on CLOCK_MONOTONIC only/' \
      config/sim.toml > "$work/sim-$1.toml"
  printf '\n[realtime]\npriority = 80\nlock_memory = true\nprefault_stack_kib = 256\n' >> "$work/sim-$1.toml"
}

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

for hz in 1000 4000; do
  period=$((1000000 / hz))
  window=$((period * 6 / 10))
  config "$period" "$window"
  loops=$((secs * hz))
  : > "$work/t.txt"; : > "$work/c.txt"
  for i in $(seq "$pairs"); do
    line=$(./target/release/tandemd --config "$work/sim-$period.toml" --report-timing --run-for "$secs" 2>/dev/null | grep '^timing:')
    read -r t50 t99 tmax < <(echo "$line" | sed -E 's/.*p50 ([0-9]+) us, p99 ([0-9]+) us, max ([0-9]+) us.*/\1 \2 \3/')
    read -r c50 c99 cmax < <(cyclictest -m -p 80 -i "$period" -l "$loops" -q -h 10000 | cyclic_stats)
    echo "$t50 $t99 $tmax" >> "$work/t.txt"
    echo "$c50 $c99 $cmax" >> "$work/c.txt"
    echo "${hz} Hz pair $i: tandemd p50 ${t50} p99 ${t99} max ${tmax} us | cyclictest p50 ${c50} p99 ${c99} max ${cmax} us"
  done
  for k in 1 2 3; do
    tm=$(cut -d' ' -f"$k" "$work/t.txt" | median)
    cm=$(cut -d' ' -f"$k" "$work/c.txt" | median)
    name=$(echo "p50 p99 max" | cut -d' ' -f"$k")
    ratio=$(awk -v a="$tm" -v b="$cm" 'BEGIN { if (b > 0) printf "%.2f", a / b; else print "n/a" }')
    echo "${hz} Hz median ${name}: tandemd ${tm} us, cyclictest ${cm} us, ratio ${ratio}"
  done
done
