-- Every start of the daemon (`damwatch run`). A row is written at start and `stopped_at` set
-- at a clean stop (SIGTERM, SIGINT); `last_seen_at` is updated by the time-driven checks (at
-- least hourly). A row other than the running daemon's with no `stopped_at` is a run that
-- died: a crash, a kill (systemd's watchdog, the out-of-memory killer, SIGKILL) or a power
-- cut. Once a later start has kept running for `[daemon] stable_after`, it emails every
-- recipient that damwatch runs again, listing those runs, and sets their `reported_at`.
-- `damwatch status` shows the running daemon and the last run. Same portability rules as the
-- first migration.
CREATE TABLE daemon_runs (
    id INTEGER PRIMARY KEY,
    -- Process id and start time (damwatch::store::attempts::run_id).
    run TEXT NOT NULL UNIQUE,
    host TEXT NOT NULL,
    damwatch_version TEXT NOT NULL,
    started_at TEXT NOT NULL,
    last_seen_at TEXT NOT NULL,
    stopped_at TEXT,
    -- When a later run emailed that it runs again after this one died (NULL: not yet).
    reported_at TEXT
);
