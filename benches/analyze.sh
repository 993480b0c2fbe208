#!/usr/bin/env bash
# End-to-end benchmark of `damwatch analyze` on simulated wall epoch pairs, with the same-run
# numpy baseline. Usage: benches/analyze.sh [SIZES...]   (default: 1000000 5000000 20000000)
#
# For each size it writes a reference and a current epoch (LAS and LAZ) with `damwatch
# simulate`, then measures with /usr/bin/time -v: the floor of reading both files (`cat` of the
# LAS files from the page cache; for LAZ, `damwatch info` of each file, which decompresses every
# point and does nothing else), `damwatch analyze` on LAS and on LAZ (JSON to /dev/null), and
# benches/baseline.py (laspy + numpy per-field SVD with two rounds of 3-sigma clipping). Prints a
# markdown table.
set -euo pipefail
cd "$(dirname "$0")/.."
sizes=("$@")
[ ${#sizes[@]} -gt 0 ] || sizes=(1000000 5000000 20000000)
out=benches/out
mkdir -p "$out"
if [ ! -x /usr/bin/time ]; then
  apt-get install -y time >/dev/null
fi
if [ ! -x benches/.venv/bin/python ]; then
  python3 -m venv benches/.venv
  benches/.venv/bin/pip install -q numpy 'laspy[lazrs]'
fi
cargo build --release -q
bin=target/release/damwatch

measure() { # label, command... -> "seconds peak_kib"
  local log="$out/time.log"
  /usr/bin/time -v "${@}" >/dev/null 2>"$log" || { cat "$log" >&2; return 1; }
  local wall rss
  wall=$(awk -F': ' '/Elapsed \(wall clock\)/ {print $2}' "$log")
  rss=$(awk -F': ' '/Maximum resident set size/ {print $2}' "$log")
  # m:ss.ss or h:mm:ss
  python3 -c "import sys; p='$wall'.split(':'); s=sum(float(x)*60**i for i,x in enumerate(reversed(p))); print(f'{s:.3f} $rss')"
}

echo "| points/epoch | input | file MB (2 files) | read floor s | damwatch s | M points/s | peak MB | peak / input | numpy s | speed-up |"
echo "|---|---|---|---|---|---|---|---|---|---|"
for n in "${sizes[@]}"; do
  # 100 m × 20 m wall, 2 m fields; spacing from the point count. 0.5 % of the points sit 2–30 cm
  # in front of the wall (leaves, cables: ALGORITHM.md step 4), which residual clipping removes.
  spacing=$(python3 -c "print(f'{(2000.0/$n)**0.5:.6f}')")
  for ext in las laz; do
    for e in ref cur; do
      f="$out/wall-$n-$e.$ext"
      [ -f "$f" ] && continue
      seed=1; tilt=()
      if [ "$e" = cur ]; then seed=2; tilt=(--tilt 003_010:u:0.05 --tilt 005_020:v:0.2 --offset 007_030:0.004); fi
      "$bin" simulate --kind wall --size 100x20 --spacing "$spacing" --field-size 2 \
        --vegetation 0,0,100,20:0.005 --seed "$seed" "${tilt[@]}" --format "$ext" --out "$f" >/dev/null
    done
  done
  for ext in las laz; do
    r="$out/wall-$n-ref.$ext"; c="$out/wall-$n-cur.$ext"
    bytes=$(( $(stat -c %s "$r") + $(stat -c %s "$c") ))
    mb=$(python3 -c "print(f'{$bytes/1e6:.0f}')")
    cat "$r" "$c" >/dev/null
    if [ "$ext" = las ]; then
      read -r cat_s _ < <(measure cat "$r" "$c")
    else
      read -r ref_s _ < <(measure "$bin" info "$r")
      read -r cur_s _ < <(measure "$bin" info "$c")
      cat_s=$(python3 -c "print($ref_s + $cur_s)")
    fi
    read -r dw_s dw_kib < <(measure "$bin" analyze "$r" "$c" --field-size 2 --format json)
    if [ "$ext" = las ]; then
      read -r py_s _ < <(measure benches/.venv/bin/python benches/baseline.py "$r" "$c" 2 "$out/baseline.json")
    else
      py_s="-"
    fi
    python3 - "$n" "$ext" "$mb" "$cat_s" "$dw_s" "$dw_kib" "$bytes" "$py_s" <<'PY'
import sys
n, ext, mb, cat_s, dw_s, kib, b, py = sys.argv[1:]
n = int(n); dw = float(dw_s); kib = int(kib); b = int(b)
speed = f"{float(py)/dw:.1f}x" if py != "-" else "-"
print(f"| {n:,} | {ext} | {mb} | {float(cat_s):.2f} | {dw:.2f} | {2*n/dw/1e6:.1f} | {kib/1024:.0f} | {kib*1024/b:.1%} | {py} | {speed} |")
PY
  done
done
