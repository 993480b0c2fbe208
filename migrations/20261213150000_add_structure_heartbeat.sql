-- The last heartbeat email queued for a structure (its `heartbeat_every`), RFC 3339 UTC as in
-- the first migration; NULL while none was. Kept with the structure, so that a restart of the
-- daemon neither repeats a heartbeat nor skips one. Plain ALTER TABLE ADD COLUMN, as in
-- PostgreSQL.
ALTER TABLE structures ADD COLUMN heartbeat_at TEXT;
