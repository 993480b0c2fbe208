#!/usr/bin/env bash
# Read throughput and peak memory per input format on one simulated epoch, in the same run as
# the Python readers a user would otherwise use: laspy (LAS, LAZ), pye57 (E57), plyfile (PLY)
# and numpy.loadtxt (XYZ, PTS, PTX). Usage: benches/formats.sh [POINTS] (default 5000000).
set -euo pipefail
cd "$(dirname "$0")/.."
n=${1:-5000000}
out=benches/out/formats
mkdir -p "$out"
[ -x /usr/bin/time ] || apt-get install -y time >/dev/null
if [ ! -x benches/.venv-formats/bin/python ]; then
  python3 -m venv benches/.venv-formats
  benches/.venv-formats/bin/pip install -q numpy 'laspy[lazrs]' pye57 plyfile
fi
py=benches/.venv-formats/bin/python
cargo build --release -q
bin=target/release/damwatch
# A 100 m × 20 m wall; spacing from the point count.
spacing=$(python3 -c "print(f'{(2000.0/$n)**0.5:.6f}')")
for ext in las laz e57 ply xyz pts ptx; do
  f="$out/wall-$n.$ext"
  [ -f "$f" ] || "$bin" simulate --kind wall --size 100x20 --spacing "$spacing" --seed 1 --out "$f" >/dev/null
done

measure() { # command... -> "seconds peak_kib"
  local log="$out/time.log"
  /usr/bin/time -v "$@" >/dev/null 2>"$log" || { cat "$log" >&2; return 1; }
  python3 - "$log" <<'PY'
import sys
t = open(sys.argv[1]).read().splitlines()
wall = next(l.split(": ")[1] for l in t if "Elapsed (wall clock)" in l)
rss = next(l.split(": ")[1] for l in t if "Maximum resident set size" in l)
s = sum(float(x) * 60**i for i, x in enumerate(reversed(wall.split(":"))))
print(f"{s:.3f} {rss}")
PY
}

cat > "$out/read.py" <<'PY'
import sys
import numpy as np
fmt, path = sys.argv[1], sys.argv[2]
if fmt in ("las", "laz"):
    import laspy
    las = laspy.read(path)
    xyz = np.column_stack([las.x, las.y, las.z])
elif fmt == "e57":
    import pye57
    e = pye57.E57(path)
    xyz = np.concatenate([np.column_stack([d["cartesianX"], d["cartesianY"], d["cartesianZ"]])
                          for d in (e.read_scan(i, ignore_missing_fields=True)
                                    for i in range(e.scan_count))])
elif fmt == "ply":
    from plyfile import PlyData
    v = PlyData.read(path)["vertex"]
    xyz = np.column_stack([v["x"], v["y"], v["z"]])
elif fmt == "xyz":
    xyz = np.loadtxt(path, usecols=(0, 1, 2))
elif fmt == "pts":
    xyz = np.loadtxt(path, skiprows=1, usecols=(0, 1, 2))
elif fmt == "ptx":
    xyz = np.loadtxt(path, skiprows=10, usecols=(0, 1, 2))
print(len(xyz))
PY

echo "| format | file MB | damwatch info s | M points/s | peak MB | Python reader | Python s | damwatch speed-up |"
echo "|---|---|---|---|---|---|---|---|"
for ext in las laz e57 ply xyz pts ptx; do
  f="$out/wall-$n.$ext"
  mb=$(python3 -c "import os; print(f'{os.path.getsize(\"$f\")/1e6:.0f}')")
  cat "$f" >/dev/null
  read -r d_s d_kib < <(measure "$bin" info "$f" --format json)
  case $ext in las|laz) who=laspy;; e57) who=pye57;; ply) who=plyfile;; *) who=numpy.loadtxt;; esac
  read -r p_s _ < <(measure "$py" "$out/read.py" "$ext" "$f")
  python3 -c "print(f'| $ext | $mb | {$d_s:.2f} | {$n/$d_s/1e6:.1f} | {$d_kib/1024:.0f} | $who | {$p_s:.2f} | {$p_s/$d_s:.1f}x |')"
done
