#!/usr/bin/env bash
# The daemon's cost per epoch against `damwatch analyze` on the same files, in the same run.
# Usage: benches/daemon.sh [POINTS_PER_EPOCH]   (default 5000000)
# DAMWATCH_BENCH_FIELD_SIZE=0.5 uses fields of that size (m) instead of 2 m: 8 000 fields on the
# wall instead of 500, for the per-field costs of the store and the rules.
# DAMWATCH_BENCH_KEEP=1 keeps the run's work folder (the epochs it dropped, the database, the
# daemon's log and the emails) instead of removing it.
# DAMWATCH_BIN=path uses that binary instead of building the release one (a quick smoke test of
# the script itself with the debug build and a small size; its numbers mean nothing).
#
# Makes a reference and three current epochs of a 100 m x 20 m wall (2 m fields) with
# `damwatch simulate` (LAS), then:
#   1. baseline: `damwatch analyze REF CUR_k` for k = 1..3 (JSON to /dev/null), wall time;
#   2. the daemon (`damwatch run`, release build) with a loopback aiosmtpd (tests/smtp/server.py,
#      plain SMTP): the reference is dropped and processed first; then each current epoch is
#      renamed into the drop folder and timed from the rename (arrival) to the moment its
#      transaction is visible in the database (committed; polled every 5 ms, read-only) and to
#      the moment the SMTP server has written the email (it writes before answering 250, so
#      this is "accepted"; polled every 5 ms).
# The current epochs alternate deformed / undeformed / deformed, so each one changes an alert
# (firing, resolved, firing) and causes exactly one email. Prints a markdown table.
#
# The daemon's work per epoch differs from analyze's: it reads and fits only the current file
# (the reference's fit is stored), but also hashes the file, runs the C2C detail against the
# kept reference file, stores every field result, comparison and trend, evaluates the rules
# and draws two PNGs for the email. Its arrival time includes the watcher's check interval
# (settle / 4 = 25 ms here, clamped to >= 20 ms).
set -euo pipefail
cd "$(dirname "$0")/.."
n="${1:-5000000}"
fs="${DAMWATCH_BENCH_FIELD_SIZE:-2}"
out=benches/out/daemon
mkdir -p "$out"
sh tests/smtp/make_venv.sh
py=tests/smtp/.venv/bin/python
if [ -n "${DAMWATCH_BIN:-}" ]; then
  bin="$DAMWATCH_BIN"
else
  cargo build --release -q
  bin=target/release/damwatch
fi
echo "load average before: $(cut -d' ' -f1-3 /proc/loadavg)"

# Same wall and spacing as benches/analyze.sh: n points per epoch over 2000 m^2.
spacing=$(python3 -c "print(f'{(2000.0/$n)**0.5:.6f}')")
sim() { # name seed [deformations...]
  local f="$out/$1.las"; shift
  local seed="$1"; shift
  [ -f "$f" ] || "$bin" simulate --kind wall --size 100x20 --spacing "$spacing" --field-size "$fs" \
    --vegetation 0,0,100,20:0.005 --seed "$seed" "$@" --format las --out "$f" >/dev/null
}
moved=(--tilt 003_010:u:0.05 --tilt 005_020:v:0.2 --offset 007_030:0.004)
sim "wall-$n-$fs-ref" 1
sim "wall-$n-$fs-cur1" 2 "${moved[@]}"
sim "wall-$n-$fs-cur2" 3
sim "wall-$n-$fs-cur3" 4 "${moved[@]}"

"$py" - "$bin" "$out" "$n" "$fs" <<'PY'
import os, shutil, sqlite3, statistics, subprocess, sys, tempfile, time
from pathlib import Path

bin_, out, n, fs = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
ref = out / f"wall-{n}-{fs}-ref.las"
curs = [out / f"wall-{n}-{fs}-cur{k}.las" for k in (1, 2, 3)]

# 1. Baseline: analyze, same files, same run (page cache warm for both after the first read).
for f in [ref, *curs]:
    with open(f, "rb") as fh:
        while fh.read(1 << 24):
            pass
analyze = []
for c in curs:
    t0 = time.perf_counter()
    subprocess.run([bin_, "analyze", str(ref), str(c), "--field-size", fs, "--format", "json"],
                   check=True, stdout=subprocess.DEVNULL)
    analyze.append(time.perf_counter() - t0)

# 2. The daemon.
work = Path(tempfile.mkdtemp(prefix="damwatch-bench-", dir=out))
drop = work / "drop"; drop.mkdir()
mails = work / "mails"; mails.mkdir()
server = subprocess.Popen(
    [sys.executable, "tests/smtp/server.py", "--mode", "plain", "--out", str(mails)],
    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
port = int(server.stdout.readline().split()[1])
(work / "damwatch.toml").write_text(f"""
version = 1
[store]
path = "damwatch.db"
[daemon]
settle = "100ms"
[smtp]
host = "127.0.0.1"
port = {port}
tls = "none"
from = "damwatch <damwatch@dam.example.org>"
[[structure]]
name = "wall"
drop = "drop"
surface = "concrete"
field_size = {float(fs)}
  [structure.recipients]
  warning = ["eng@dam.example.org"]
  [[structure.rule]]
  name = "moved"
  metric = "offset"
  level = "warning"
  above = 0.003
""")
log = open(work / "daemon.log", "w")
daemon = subprocess.Popen([bin_, "run", "--config", str(work / "damwatch.toml")],
                          stderr=log, stdout=subprocess.DEVNULL)
db_path = work / "damwatch.db"

def accepted():
    try:
        c = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=1)
        try:
            return c.execute("SELECT COUNT(*) FROM epochs WHERE status = 'accepted'").fetchone()[0]
        finally:
            c.close()
    except sqlite3.Error:
        return 0

def wait(cond, limit=600):
    t0 = time.perf_counter()
    while not cond():
        if time.perf_counter() - t0 > limit:
            raise SystemExit("timed out; see " + str(work / "daemon.log"))
        time.sleep(0.005)
    return time.perf_counter()

def arrive(src, k):
    # Copy beside the drop folder (same file system), then rename in: an arrival by rename.
    tmp = drop / f".{k}.las.part"
    shutil.copyfile(src, tmp)
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    t0 = time.perf_counter()
    os.rename(tmp, drop / f"2026-01-{k + 1:02d}T08-00.las")
    return t0

time.sleep(1.0)  # start-up: migrations, watcher armed
t0 = arrive(ref, 0)
ref_commit = wait(lambda: accepted() >= 1) - t0
commit, email = [], []
for k, c in enumerate(curs, start=1):
    t0 = arrive(c, k)
    commit.append(wait(lambda: accepted() >= k + 1) - t0)
    email.append(wait(lambda: (mails / f"{k:04d}.eml").exists()) - t0)
daemon.terminate()
daemon.wait(timeout=60)
server.stdin.close()
server.wait(timeout=10)

med = statistics.median
print()
print(f"| points/epoch | analyze s (median of 3) | daemon arrival→commit s (median of 3) | overhead | arrival→email accepted s | reference arrival→commit s |")
print("|---|---|---|---|---|---|")
over = (med(commit) - med(analyze)) / med(analyze)
print(f"| {n:,} ({fs} m fields) | {med(analyze):.2f} | {med(commit):.2f} | {over:+.0%} | {med(email):.2f} | {ref_commit:.2f} |")
print()
print("per epoch: analyze " + ", ".join(f"{x:.2f}" for x in analyze)
      + " s; daemon commit " + ", ".join(f"{x:.2f}" for x in commit)
      + " s; email " + ", ".join(f"{x:.2f}" for x in email) + " s")
received = len(list(mails.glob('*.eml')))
if os.environ.get("DAMWATCH_BENCH_KEEP") == "1":
    print(f"emails received: {received}; work folder kept: {work}")
else:
    # Copies of every epoch and the database: hundreds of MB a run.
    shutil.rmtree(work, ignore_errors=True)
    print(f"emails received: {received}; work folder removed (DAMWATCH_BENCH_KEEP=1 keeps it)")
PY
echo "load average after: $(cut -d' ' -f1-3 /proc/loadavg)"
