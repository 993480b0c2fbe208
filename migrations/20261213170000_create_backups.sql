-- Every copy `damwatch backup` wrote and checked: where, how large, what it holds. `damwatch
-- status` and the heartbeat email show the last one, so that backups that stopped (a full
-- backup disk, a disabled timer) are noticed. A row is written after its copy was checked and
-- renamed into place, so the copy itself never holds its own row. Same portability rules as the
-- first migration.
CREATE TABLE backups (
    id INTEGER PRIMARY KEY,
    -- The copy, as given or made from --to.
    path TEXT NOT NULL,
    size_bytes BIGINT NOT NULL,
    -- What the copy holds: its epochs, and the newest epoch's processed_at (NULL: none).
    epochs BIGINT NOT NULL,
    last_processed_at TEXT,
    started_at TEXT NOT NULL,
    finished_at TEXT NOT NULL
);
