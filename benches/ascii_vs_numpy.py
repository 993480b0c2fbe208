#!/usr/bin/env python3
"""Delimited-text read speed: `damwatch info` against `numpy.loadtxt` on the same file.

Makes benches/.venv (numpy) on first use, writes a 5 000 000 line `x y z` file with 4 decimals
to benches/out/ (about 150 MB; kept for re-runs), builds the release binary, then times, in the
same run and on the same warm file, `damwatch info FILE --format json` (whole file read through
the streaming reader) and `numpy.loadtxt(FILE)`. Each is run `--repeat` times (default 3) and the
best time is reported.

Run: python3 benches/ascii_vs_numpy.py [--lines N] [--repeat K]
"""

import argparse
import json
import os
import subprocess
import sys
import time
import venv

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
VENV = os.path.join(HERE, ".venv")
OUT = os.path.join(HERE, "out")


def ensure_venv():
    py = os.path.join(VENV, "bin", "python")
    if os.path.realpath(sys.prefix) == os.path.realpath(VENV):
        return
    if not os.path.exists(py):
        venv.create(VENV, with_pip=True)
        subprocess.check_call([py, "-m", "pip", "install", "--quiet", "numpy"])
    os.execv(py, [py, os.path.abspath(__file__)] + sys.argv[1:])


def main():
    import numpy as np

    ap = argparse.ArgumentParser()
    ap.add_argument("--lines", type=int, default=5_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    os.makedirs(OUT, exist_ok=True)
    path = os.path.join(OUT, "points-%d.xyz" % args.lines)
    if not os.path.exists(path):
        rng = np.random.default_rng(1)
        p = rng.uniform(0, 100, size=(args.lines, 3)) + np.array([2_600_000.0, 1_200_000.0, 400.0])
        tmp = path + ".part"
        np.savetxt(tmp, p, fmt="%.4f")
        os.replace(tmp, path)
    size_mb = os.path.getsize(path) / 1e6

    subprocess.check_call(["cargo", "build", "--release", "--quiet", "--bin", "damwatch"], cwd=ROOT)
    exe = os.path.join(ROOT, "target", "release", "damwatch")

    def best(fn):
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            result = fn()
            times.append(time.perf_counter() - t0)
        return min(times), result

    def run_damwatch():
        out = subprocess.run([exe, "info", path, "--format", "json"], check=True, capture_output=True)
        return json.loads(out.stdout)

    # Warm the page cache once so neither side pays for the disk.
    with open(path, "rb") as f:
        while f.read(1 << 24):
            pass
    t_dw, info = best(run_damwatch)
    t_np, arr = best(lambda: np.loadtxt(path))
    assert info["points"] == len(arr), (info["points"], len(arr))
    for k in range(3):
        assert info["bounds"]["min"][k] == arr[:, k].min()
        assert info["bounds"]["max"][k] == arr[:, k].max()

    print("file: %s (%d lines, %.0f MB)" % (os.path.relpath(path, ROOT), len(arr), size_mb))
    print("damwatch info : %.3f s  (%.1f M lines/s; its own read_seconds %.3f s)" % (t_dw, len(arr) / t_dw / 1e6, info["read_seconds"]))
    print("numpy.loadtxt : %.3f s  (%.1f M lines/s, numpy %s)" % (t_np, len(arr) / t_np / 1e6, np.__version__))
    print("ratio         : damwatch is %.1fx faster" % (t_np / t_dw))


if __name__ == "__main__":
    ensure_venv()
    main()
