-- The slot of the last heartbeat email queued for a structure (its `heartbeat_every`): the
-- first one's time plus whole intervals, so that the heartbeats keep their weekday and hour.
-- RFC 3339 UTC as in the first migration; NULL while none was. Kept with the structure, so that
-- a restart of the daemon does not repeat a heartbeat. Plain ALTER TABLE ADD COLUMN, as in
-- PostgreSQL.
ALTER TABLE structures ADD COLUMN heartbeat_at TEXT;
