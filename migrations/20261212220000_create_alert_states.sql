-- The daemon's alert state machine (alert::rules): one serialised state per structure, field and
-- rule, and every transition it produced, written in the epoch's transaction.
CREATE TABLE alert_states (
    structure_id BIGINT NOT NULL REFERENCES structures (id),
    -- Field id, or '' for a structure-wide alert (as in `alerts`).
    field_id TEXT NOT NULL DEFAULT '',
    alert TEXT NOT NULL,
    state_json TEXT NOT NULL,
    updated_at TEXT NOT NULL,
    PRIMARY KEY (structure_id, field_id, alert)
);

CREATE TABLE alert_transitions (
    id INTEGER PRIMARY KEY,
    structure_id BIGINT NOT NULL REFERENCES structures (id),
    epoch_id BIGINT REFERENCES epochs (id),
    transition_json TEXT NOT NULL,
    notify BOOLEAN NOT NULL,
    at TEXT NOT NULL
);
CREATE INDEX alert_transitions_by_structure ON alert_transitions (structure_id, id);

