-- Files the daemon began to process and did not finish: a row is written (and committed) before
-- a dropped file is read and deleted when its processing ends, whatever the outcome, or when
-- the daemon stops cleanly in the middle of it. A row that outlives its run (`run` is not the
-- running daemon's) therefore marks a run that died on this file: a crash, a kill by systemd's
-- watchdog for making no progress, the kernel's out-of-memory killer, a power cut. After
-- `damwatch::store::attempts::STOPS_BEFORE_SET_ASIDE` such runs the file is recorded as a failed
-- epoch and quarantined instead of being read again, so that one file cannot stop monitoring
-- of every structure for good (systemd gives up restarting a unit that keeps failing). Those
-- rows stay, with the failed epoch, as the record of what happened. Same portability rules as
-- the first migration.
CREATE TABLE file_attempts (
    id INTEGER PRIMARY KEY,
    -- The structure's name, as configured (its row may not exist before its first epoch).
    structure TEXT NOT NULL,
    file_path TEXT NOT NULL,
    -- The file as it was when the attempt began: a file rewritten since is a new file.
    size_bytes BIGINT NOT NULL,
    mtime TEXT NOT NULL,
    -- The daemon run that made the attempt (process id and start time).
    run TEXT NOT NULL,
    started_at TEXT NOT NULL,
    -- The failed epoch the file was recorded as once it had stopped the daemon too often.
    failed_epoch_id BIGINT REFERENCES epochs (id)
);
CREATE INDEX file_attempts_by_file ON file_attempts (structure, file_path);
