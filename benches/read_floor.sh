#!/usr/bin/env bash
# What a memory-mapped LAS reader would save: one pass over a simulated 5 M point wall epoch
# from the page cache, by read(2) into 128 KiB (as damwatch reads) and by mmap(2) of 4 MiB
# windows, both decoding every record (benches/read_floor.c). analyze makes three such passes
# per pair (the frame's plane pass and the placing of each epoch).
# Usage: benches/read_floor.sh [POINTS]   (default 5000000; needs a C compiler)
set -euo pipefail
cd "$(dirname "$0")/.."
n=${1:-5000000}
out=benches/out
mkdir -p "$out"
cargo build --release --quiet
f="$out/wall-$n-ref.las"
if [ ! -f "$f" ]; then
  spacing=$(python3 -c "print(f'{(2000.0/$n)**0.5:.6f}')")
  target/release/damwatch simulate --kind wall --size 100x20 --spacing "$spacing" --field-size 2 \
    --vegetation 0,0,100,20:0.005 --seed 1 --format las --out "$f" >/dev/null
fi
bin="$out/read_floor"
if [ ! -x "$bin" ] || [ benches/read_floor.c -nt "$bin" ]; then
  cc -O2 benches/read_floor.c -o "$bin"
fi
cat "$f" >/dev/null
"$bin" "$f" 5
