-- Structures, epochs, per-field results, comparisons and trends.
--
-- Portable SQL: the same schema should move to PostgreSQL with the queries unchanged.
-- * Timestamps are TEXT in RFC 3339 UTC with a fixed width (2026-12-12T08:00:00.000Z), so they
--   sort as text and compare the same in both databases.
-- * Floating-point columns are DOUBLE PRECISION (REAL affinity in SQLite; in PostgreSQL plain
--   REAL would be 4-byte floats, which lose millimetres on world coordinates of 5 600 000 m).
--   NaN (not computed) is stored as NULL.
-- * Counts are BIGINT; booleans are BOOLEAN (INTEGER 0/1 in SQLite).
-- * `id INTEGER PRIMARY KEY` is SQLite's auto-assigned row id; in PostgreSQL it becomes
--   `id BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY`. That is the one line per table that
--   differs.
-- * structures.reference_epoch_id refers forward to epochs: SQLite checks foreign keys when rows
--   are written, so the order of CREATE TABLE does not matter; PostgreSQL would add that
--   constraint with ALTER TABLE after creating epochs.

CREATE TABLE structures (
    id INTEGER PRIMARY KEY,
    -- [a-z0-9-]+, as configured.
    name TEXT NOT NULL UNIQUE,
    -- The structure's configuration as last seen by an ingest, JSON.
    config_json TEXT NOT NULL,
    -- The structure frame (origin, u, v, w, orientation, extent), JSON; frozen from the first
    -- reference and never recomputed. NULL until a reference epoch was accepted.
    frame_json TEXT,
    -- The grid of fields and the layout it was made from, JSON; frozen with the frame.
    grid_json TEXT,
    -- The epoch every new epoch is compared with (changed only by a recorded rebaseline).
    reference_epoch_id BIGINT REFERENCES epochs (id),
    created_at TEXT NOT NULL,
    updated_at TEXT NOT NULL
);

CREATE TABLE epochs (
    id INTEGER PRIMARY KEY,
    structure_id BIGINT NOT NULL REFERENCES structures (id),
    file_path TEXT NOT NULL,
    -- Lowercase hex SHA-256 of the file's bytes: an epoch is identified by its content.
    sha256 TEXT NOT NULL,
    size_bytes BIGINT NOT NULL,
    -- Points read from the file (NULL when it could not be read).
    point_count BIGINT,
    -- Points that fell into at least one field.
    points_in_fields BIGINT,
    -- Density used for expected counts, points per m² (the reference's, for later epochs).
    density_per_m2 DOUBLE PRECISION,
    acquired_at TEXT NOT NULL,
    acquired_at_source TEXT NOT NULL
        CHECK (acquired_at_source IN ('sidecar', 'file', 'name', 'mtime')),
    -- From the sidecar NAME.json, when there is one.
    water_level_m DOUBLE PRECISION,
    temperature_c DOUBLE PRECISION,
    notes TEXT,
    status TEXT NOT NULL CHECK (status IN ('accepted', 'failed', 'quarantined')),
    -- Why the epoch failed ("what failed: why"); NULL when accepted.
    error TEXT,
    -- Provenance: the parameters used (layout, fit, compare), JSON; the program version; the
    -- reference the epoch was compared with (NULL for the first reference itself).
    parameters_json TEXT NOT NULL,
    damwatch_version TEXT NOT NULL,
    reference_epoch_id BIGINT REFERENCES epochs (id),
    processed_at TEXT NOT NULL,
    UNIQUE (structure_id, sha256)
);
CREATE INDEX epochs_by_time ON epochs (structure_id, status, acquired_at, id);

CREATE TABLE rebaselines (
    id INTEGER PRIMARY KEY,
    structure_id BIGINT NOT NULL REFERENCES structures (id),
    old_reference_epoch_id BIGINT REFERENCES epochs (id),
    new_reference_epoch_id BIGINT NOT NULL REFERENCES epochs (id),
    reason TEXT NOT NULL,
    done_by TEXT NOT NULL,
    done_at TEXT NOT NULL
);
CREATE INDEX rebaselines_by_structure ON rebaselines (structure_id, id);

-- One field in one epoch (ALGORITHM.md step 5): every number of FieldFit, enough to compare the
-- epoch again later without reading its file.
CREATE TABLE field_results (
    id INTEGER PRIMARY KEY,
    epoch_id BIGINT NOT NULL REFERENCES epochs (id),
    field_id TEXT NOT NULL,
    -- Position of the field in the frozen grid's list.
    field_index BIGINT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('ok', 'high_rms', 'rejected', 'no_data', 'error')),
    reason TEXT NOT NULL,
    points BIGINT NOT NULL,
    points_after_sor BIGINT NOT NULL,
    points_clipped BIGINT NOT NULL,
    sor_rounds BIGINT NOT NULL,
    points_used BIGINT NOT NULL,
    fill DOUBLE PRECISION,
    coverage DOUBLE PRECISION,
    -- World frame, metres.
    centroid_x DOUBLE PRECISION,
    centroid_y DOUBLE PRECISION,
    centroid_z DOUBLE PRECISION,
    -- World frame, unit vector.
    normal_x DOUBLE PRECISION,
    normal_y DOUBLE PRECISION,
    normal_z DOUBLE PRECISION,
    -- Structure frame (u, v, w), metres.
    centroid_u DOUBLE PRECISION,
    centroid_v DOUBLE PRECISION,
    centroid_w DOUBLE PRECISION,
    normal_u DOUBLE PRECISION,
    normal_v DOUBLE PRECISION,
    normal_w DOUBLE PRECISION,
    rms_m DOUBLE PRECISION,
    rms_initial_m DOUBLE PRECISION,
    -- In-plane eigenvalues, m².
    lambda1_m2 DOUBLE PRECISION,
    lambda2_m2 DOUBLE PRECISION,
    -- OLS plane w = a·u + b·v + c about the field centre and its 3×3 covariance (row-major).
    ols_a DOUBLE PRECISION,
    ols_b DOUBLE PRECISION,
    ols_c_m DOUBLE PRECISION,
    ols_cov_00 DOUBLE PRECISION,
    ols_cov_01 DOUBLE PRECISION,
    ols_cov_02 DOUBLE PRECISION,
    ols_cov_10 DOUBLE PRECISION,
    ols_cov_11 DOUBLE PRECISION,
    ols_cov_12 DOUBLE PRECISION,
    ols_cov_20 DOUBLE PRECISION,
    ols_cov_21 DOUBLE PRECISION,
    ols_cov_22 DOUBLE PRECISION,
    UNIQUE (epoch_id, field_id)
);

-- One field of one epoch compared with another epoch: the reference, or the previous accepted
-- epoch by acquisition time. History is kept: when a late, older epoch is placed between two
-- others, the later one gets a new 'previous' row against it; the old row stays.
CREATE TABLE comparisons (
    id INTEGER PRIMARY KEY,
    epoch_id BIGINT NOT NULL REFERENCES epochs (id),
    field_id TEXT NOT NULL,
    against TEXT NOT NULL CHECK (against IN ('reference', 'previous')),
    other_epoch_id BIGINT NOT NULL REFERENCES epochs (id),
    -- The ingest whose transaction computed this row (its parameters_json applies).
    computed_in_epoch_id BIGINT NOT NULL REFERENCES epochs (id),
    status TEXT NOT NULL CHECK (status IN ('ok', 'high_rms', 'rejected', 'no_data', 'error')),
    reason TEXT NOT NULL,
    angle_gon DOUBLE PRECISION,
    tilt_u_gon DOUBLE PRECISION,
    tilt_v_gon DOUBLE PRECISION,
    centroid_distance_m DOUBLE PRECISION,
    offset_m DOUBLE PRECISION,
    change_n_m DOUBLE PRECISION,
    diagonal_m DOUBLE PRECISION,
    sigma_tilt_u_gon DOUBLE PRECISION,
    sigma_tilt_v_gon DOUBLE PRECISION,
    sigma_offset_m DOUBLE PRECISION,
    lod95_change_n_m DOUBLE PRECISION,
    chi2 DOUBLE PRECISION,
    significant BOOLEAN NOT NULL,
    -- Cloud-to-cloud detail where it ran (NULL otherwise).
    c2c_points BIGINT,
    c2c_pct_within_change DOUBLE PRECISION,
    c2c_median_m DOUBLE PRECISION,
    -- {"edges_m": [...], "counts": [...]}
    c2c_histogram_json TEXT,
    UNIQUE (epoch_id, field_id, against, other_epoch_id)
);
CREATE INDEX comparisons_by_other ON comparisons (other_epoch_id, against);

-- Trend statistics of one field and metric over the epochs compared with one reference, as
-- computed by one ingest. The latest row per (structure, field, metric, reference) is current.
CREATE TABLE trends (
    id INTEGER PRIMARY KEY,
    structure_id BIGINT NOT NULL REFERENCES structures (id),
    field_id TEXT NOT NULL,
    metric TEXT NOT NULL CHECK (metric IN ('change_n', 'angle', 'offset', 'tilt_u', 'tilt_v')),
    reference_epoch_id BIGINT NOT NULL REFERENCES epochs (id),
    computed_at_epoch_id BIGINT NOT NULL REFERENCES epochs (id),
    computed_at TEXT NOT NULL,
    -- Time origin of the intercepts: t = 0 years at the reference's acquisition time.
    t0 TEXT NOT NULL,
    n BIGINT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('ok', 'insufficient_data')),
    sen_slope_per_year DOUBLE PRECISION,
    sen_intercept DOUBLE PRECISION,
    sen_ci_lo_per_year DOUBLE PRECISION,
    sen_ci_hi_per_year DOUBLE PRECISION,
    mk_s DOUBLE PRECISION,
    mk_var_s DOUBLE PRECISION,
    mk_z DOUBLE PRECISION,
    mk_p DOUBLE PRECISION,
    kendall_tau DOUBLE PRECISION,
    ols_slope_per_year DOUBLE PRECISION,
    ols_intercept DOUBLE PRECISION,
    ols_se_per_year DOUBLE PRECISION
);
CREATE INDEX trends_current ON trends (structure_id, reference_epoch_id, metric, field_id, id);
