#!/usr/bin/env bash
# SQLite's own cost of storing one epoch in damwatch's schema, with no driver in between: builds
# benches/sqlite_floor.c against the SQLite source the store links (the bundled copy in the
# libsqlite3-sys package the lock file names) and runs it on the project's migrations.
# Usage: benches/sqlite_floor.sh   (env FIELDS, default 10000; EPOCHS, default 8)
# Compare its per-epoch time with `cargo bench --bench store` (same rows, same settings).
set -euo pipefail
cd "$(dirname "$0")/.."
out=benches/out
mkdir -p "$out"
manifest=$(cargo metadata --format-version 1 --locked |
  python3 -c 'import json,sys; m=json.load(sys.stdin); print(next(p["manifest_path"] for p in m["packages"] if p["name"]=="libsqlite3-sys"))')
src="$(dirname "$manifest")/sqlite3"
[ -f "$src/sqlite3.c" ] || { echo "no bundled SQLite source in $src (run cargo fetch)" >&2; exit 1; }
bin="$out/sqlite_floor"
if [ ! -x "$bin" ] || [ benches/sqlite_floor.c -nt "$bin" ]; then
  # The flags of the bundled build that change what an insert does.
  cc -O3 -I"$src" benches/sqlite_floor.c "$src/sqlite3.c" -o "$bin" \
    -DSQLITE_THREADSAFE=1 -DSQLITE_DEFAULT_FOREIGN_KEYS=1 -DSQLITE_ENABLE_STAT4 \
    -DSQLITE_ENABLE_API_ARMOR -lpthread -lm -ldl
fi
"$bin" "$out/sqlite_floor.db" migrations/*.sql
rm -f "$out/sqlite_floor.db" "$out/sqlite_floor.db-wal" "$out/sqlite_floor.db-shm"
