-- Alerts, their transitions, silences and the email outbox. The daemon fills them in the same
-- transaction as the epoch whose results caused them. Same portability rules as the first
-- migration.

-- One episode of one rule for one field (or the whole structure): pending -> firing -> resolved.
-- A rule that fires again after resolving opens a new row.
CREATE TABLE alerts (
    id INTEGER PRIMARY KEY,
    structure_id BIGINT NOT NULL REFERENCES structures (id),
    -- Field id, or '' for a structure-wide (system) alert: '' rather than NULL so that it takes
    -- part in equality the same way in SQLite and PostgreSQL.
    field_id TEXT NOT NULL DEFAULT '',
    -- Identifies the configured rule (e.g. "change_n>0.03:warning") or a system check
    -- ("system:epoch_failed", "system:overdue", "system:control_moved").
    rule_key TEXT NOT NULL,
    metric TEXT NOT NULL,
    level TEXT NOT NULL CHECK (level IN ('warning', 'alarm')),
    state TEXT NOT NULL CHECK (state IN ('pending', 'firing', 'resolved')),
    -- Value of the metric at the last evaluation (units of the metric).
    value DOUBLE PRECISION,
    -- Epochs over the limit in a row (for persistence).
    consecutive BIGINT NOT NULL DEFAULT 0,
    first_epoch_id BIGINT REFERENCES epochs (id),
    last_epoch_id BIGINT REFERENCES epochs (id),
    opened_at TEXT NOT NULL,
    updated_at TEXT NOT NULL,
    resolved_at TEXT,
    acknowledged_by TEXT,
    acknowledged_at TEXT,
    acknowledge_note TEXT
);
CREATE INDEX alerts_open ON alerts (structure_id, state, rule_key, field_id);

-- Every state change of an alert, with the epoch that caused it.
CREATE TABLE alert_events (
    id INTEGER PRIMARY KEY,
    alert_id BIGINT NOT NULL REFERENCES alerts (id),
    epoch_id BIGINT REFERENCES epochs (id),
    from_state TEXT,
    to_state TEXT NOT NULL CHECK (to_state IN ('pending', 'firing', 'resolved', 'acknowledged')),
    level TEXT NOT NULL CHECK (level IN ('warning', 'alarm')),
    value DOUBLE PRECISION,
    message TEXT NOT NULL,
    at TEXT NOT NULL
);
CREATE INDEX alert_events_by_alert ON alert_events (alert_id, id);

-- A silence mutes notifications (not evaluation) for a structure, a field and/or a rule.
CREATE TABLE silences (
    id INTEGER PRIMARY KEY,
    structure_id BIGINT NOT NULL REFERENCES structures (id),
    -- NULL: every field.
    field_id TEXT,
    -- NULL: every rule.
    rule_key TEXT,
    starts_at TEXT NOT NULL,
    ends_at TEXT NOT NULL,
    reason TEXT NOT NULL,
    created_by TEXT NOT NULL,
    created_at TEXT NOT NULL,
    CHECK (ends_at > starts_at)
);
CREATE INDEX silences_by_structure ON silences (structure_id, ends_at);

-- An email to send. Kept until the SMTP server accepted it; the fixed Message-ID makes a retry
-- after an unclear failure recognisable as the same message.
CREATE TABLE outbox (
    id INTEGER PRIMARY KEY,
    structure_id BIGINT REFERENCES structures (id),
    epoch_id BIGINT REFERENCES epochs (id),
    message_id TEXT NOT NULL UNIQUE,
    -- JSON array of addresses.
    recipients_json TEXT NOT NULL,
    subject TEXT NOT NULL,
    body_text TEXT NOT NULL,
    body_html TEXT,
    status TEXT NOT NULL DEFAULT 'pending' CHECK (status IN ('pending', 'sent', 'failed')),
    attempts BIGINT NOT NULL DEFAULT 0,
    last_error TEXT,
    next_attempt_at TEXT NOT NULL,
    created_at TEXT NOT NULL,
    sent_at TEXT
);
CREATE INDEX outbox_due ON outbox (status, next_attempt_at);

-- Which transitions an email reports (one email per structure and epoch lists them all).
CREATE TABLE outbox_events (
    outbox_id BIGINT NOT NULL REFERENCES outbox (id),
    alert_event_id BIGINT NOT NULL REFERENCES alert_events (id),
    PRIMARY KEY (outbox_id, alert_event_id)
);
