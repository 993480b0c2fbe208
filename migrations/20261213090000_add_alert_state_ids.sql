-- A short, stable id for every alert state, which an operator types in `damwatch alerts ack ID`,
-- and who ended a silence early (`damwatch alerts unsilence`).
--
-- SQLite cannot add a PRIMARY KEY to an existing table, so alert_states is rebuilt: the old
-- composite primary key becomes a UNIQUE constraint (the daemon's
-- `INSERT ... ON CONFLICT (structure_id, field_id, alert) DO UPDATE` needs only that), and the
-- rows are copied over. Nothing references alert_states, so dropping the old table is safe with
-- foreign keys on. The ids of copied rows follow their last update, oldest first (portable:
-- no rowid).

CREATE TABLE alert_states_new (
    id INTEGER PRIMARY KEY,
    structure_id BIGINT NOT NULL REFERENCES structures (id),
    -- Field id, or '' for a structure-wide alert (as in `alerts`).
    field_id TEXT NOT NULL DEFAULT '',
    alert TEXT NOT NULL,
    state_json TEXT NOT NULL,
    updated_at TEXT NOT NULL,
    UNIQUE (structure_id, field_id, alert)
);

INSERT INTO alert_states_new (structure_id, field_id, alert, state_json, updated_at)
SELECT structure_id, field_id, alert, state_json, updated_at
FROM alert_states
ORDER BY updated_at, structure_id, field_id, alert;

DROP TABLE alert_states;

ALTER TABLE alert_states_new RENAME TO alert_states;

-- A silence ended before its ends_at: when and by whom (NULL: it runs to ends_at). ends_at
-- itself is kept as it was set, so the record shows what was asked for.
ALTER TABLE silences ADD COLUMN ended_at TEXT;
ALTER TABLE silences ADD COLUMN ended_by TEXT;
