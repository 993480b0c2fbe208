//! Alert rules and the alert state machine.
//!
//! In: a structure's validated rules ([`StructureRules`]), the previous alert states of that
//! structure ([`AlertState`]), one epoch's inputs ([`EpochInput`]: per field the comparison with
//! the reference, the comparison with the previous epoch and the trend statistics), the active
//! [`Silence`]s and the evaluation time. Out: an [`Evaluation`]: the new states (one per
//! structure, field and rule that has ever left `inactive`) and the [`Transition`]s between them.
//! Both are serde values: the daemon stores them as rows in the epoch's transaction, and the
//! transitions with `notify = true` become one email. Pure: no I/O, no clock, no async, no SQL.
//!
//! ## The state machine, per (structure, field, rule)
//! ```text
//! inactive/resolved ──over──> pending ──over, persistence epochs and min_duration reached──> firing
//!        ^                      │ not over                                                  │
//!        └──────────────────────┘ (cancelled)                         below clear_below ────┘──> resolved
//! ```
//! - *Over the limit*: the observed value is greater than `above` (and, with
//!   `require_significant`, the comparison's joint test is significant). For the signed metrics
//!   (`offset`, `tilt_u`, `tilt_v`) the magnitude |value| is compared, so a rule catches movement
//!   in either direction; `change_n` and `angle` are magnitudes already. Trends compare the Sen
//!   slope per year the same way (|slope| for signed metrics; the slope itself for `change_n` and
//!   `angle`, whose decrease means recovery), and only when Mann–Kendall's p ≤ `max_p` and the
//!   trend has at least `min_epochs` epochs.
//! - `persistence` counts consecutive epochs over the limit; `min_duration` is the time from the
//!   acquisition of the first of them to the current one (epochs are days to months apart, so a
//!   count alone may span an afternoon or a season).
//! - Hysteresis: a firing alert resolves only when the value drops below `clear_below` (default
//!   `above`); between the two it stays firing.
//! - A field whose status is not usable (rejected, no data, error), or a metric that cannot be
//!   computed this epoch (no previous epoch for `step:`, too few epochs for `trend:`), neither
//!   advances nor resets its deformation states: missing data is not evidence either way.
//! - Escalation: an alarm rule that starts firing while a warning rule on the same field and
//!   metric was already firing is an [`TransitionKind::Escalated`] transition (notified again).
//!   While the alarm fires, the warning's reminders are suppressed.
//! - Reminders: a firing, unacknowledged alert is reminded every `repeat_every`, and once as
//!   soon as no silence covers it if its firing was silenced.
//! - Retirement: the state of a rule id no longer configured (the rule removed or renamed)
//!   ends at the next evaluation or time-driven check: a firing one with a told
//!   [`TransitionKind::Retired`], a pending one cancelled.
//! - Silences: a silenced transition is still recorded and still moves the state, but has
//!   `notify = false` and names the silence.
//!
//! ## System alerts (structure- or field-level, level warning unless said otherwise)
//! - [`SYSTEM_EPOCH_FAILED`]: an event (no state) for each failed or quarantined epoch.
//! - [`SYSTEM_FIELD_UNUSABLE`] (level [`StructureRules::unusable_level`], warning unless
//!   configured otherwise): a field usable in the previous epoch (or, in the first epoch
//!   after a reference, in the reference) is now rejected, has no data or failed a plausibility
//!   check; resolved when it is usable again. Warning by default, because a vehicle, water or
//!   vegetation in front of a field does this every season; alarm where the surface is always
//!   in view, because a section that fell away does it too (the soil behind it rough, or its
//!   points gone).
//! - [`SYSTEM_IMPLAUSIBLE_CHANGE`] (level [`StructureRules::implausible_level`], alarm unless
//!   configured otherwise): both epochs fit the field well, but the comparison failed a
//!   plausibility check (change N over `change_max`, a centroid moved more than D/2, an angle
//!   over 100 gon). ALGORITHM.md step 8 makes such a field an `error` that raises no
//!   deformation alarm, because the numbers cannot be trusted; but a collapse looks exactly
//!   like this, so the data-quality problem itself is told at alarm level. It stays firing
//!   while the field is unusable (missing data is no all-clear) and resolves at the field's
//!   next plausible comparison. Held back with the deformation alerts when control fields
//!   moved.
//! - [`SYSTEM_OVERDUE`]: no accepted epoch within `expect_every` (raised by [`tick`]). Staleness
//!   never resolves anything, and only a new accepted epoch resolves the overdue alert itself.
//! - [`SYSTEM_DISK_LOW`]: the database's filesystem has less free space than it needs (raised
//!   by [`tick_measured`]); resolved when it has half as much again, so that a filesystem hovering
//!   at the limit does not fire and resolve at every check.
//! - [`SYSTEM_TMP_LOW`]: the temporary directory has less free space than the temporary copy
//!   of the structure's largest spilled scan so far needs (raised by [`tick_measured`]); resolved
//!   like the disk-low alert. A scan that finds no room waits, unprocessed, until there is.
//! - [`SYSTEM_BACKUP_STALE`]: with `[store] backup_every`, the last recorded database backup
//!   is older than 1.5 × that, or none was recorded that long after the structure was first
//!   watched (raised by [`tick_measured`]); resolved when a newer backup is recorded. The half
//!   interval of slack lets a daily timer with its random delay and a slow copy pass.
//! - [`SYSTEM_DROP_UNREADABLE`]: the structure's drop folder cannot be read, does not answer,
//!   or is on another file system than when the daemon started (a network mount lost or
//!   replaced), at two time-driven checks in a row (raised by [`tick_measured`]); resolved when
//!   it can be read again on its file system of the start.
//! - [`SYSTEM_CONTROL_MOVED`]: a configured stable control field moved (over the limit of a
//!   reference rule; significance alone is not enough): the epoch is probably misregistered, so its deformation
//!   transitions are held back (not emitted, states not advanced) and this one data-quality
//!   alert says so instead.

use std::collections::BTreeMap;
use std::fmt;
use std::time::Duration;

use chrono::{DateTime, TimeDelta, Utc};
use serde::{Deserialize, Serialize};

use super::{ConfigError, key, parse_duration_key};
use crate::cluster::{FieldComparison, FieldStatus};
use crate::trend::{TrendStats, TrendStatus};

/// Alert id of the failed/quarantined-epoch event.
pub const SYSTEM_EPOCH_FAILED: &str = "system:epoch_failed";
/// Alert id of a field that was usable and no longer is.
pub const SYSTEM_FIELD_UNUSABLE: &str = "system:field_unusable";
/// Alert id of a field whose two fits are good but whose change fails a plausibility check
/// (ALGORITHM.md step 8): a movement too large to believe, or a gross data problem.
pub const SYSTEM_IMPLAUSIBLE_CHANGE: &str = "system:implausible_change";
/// Alert id of a structure with no accepted epoch within `expect_every`.
pub const SYSTEM_OVERDUE: &str = "system:overdue";
/// Alert id of moved control fields (a data-quality alert).
pub const SYSTEM_CONTROL_MOVED: &str = "system:control_moved";
/// Alert id of too little free space for the database.
pub const SYSTEM_DISK_LOW: &str = "system:disk_low";

/// Alert id of too little free space in the temporary directory for a scan's temporary copy.
pub const SYSTEM_TMP_LOW: &str = "system:tmp_low";

/// Alert id of a drop folder that cannot be read or is not the one watched at start.
pub const SYSTEM_DROP_UNREADABLE: &str = "system:drop_unreadable";

/// Alert id of a database backup that is overdue (`[store] backup_every`).
pub const SYSTEM_BACKUP_STALE: &str = "system:backup_stale";

/// The database backups as the time-driven checks see them (`[store] backup_every`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BackupAge {
    /// When the last recorded backup's copy was in place (`None`: none recorded).
    pub last: Option<DateTime<Utc>>,
    /// Where the count starts without a backup: when the daemon first watched the structure.
    pub since: DateTime<Utc>,
    /// `backup_every`.
    pub every: TimeDelta,
}

/// What the time-driven checks measured besides the time (each `None` when not measured).
#[derive(Debug, Clone, Copy, Default)]
pub struct TickMeasures<'a> {
    /// The database's filesystem ([`SYSTEM_DISK_LOW`]).
    pub disk: Option<DiskSpace>,
    /// The temporary directory and its space ([`SYSTEM_TMP_LOW`]).
    pub tmp: Option<(&'a std::path::Path, DiskSpace)>,
    /// The database backups ([`SYSTEM_BACKUP_STALE`]).
    pub backup: Option<BackupAge>,
    /// The drop folder and what is wrong with it (`None` inside: nothing), for
    /// [`SYSTEM_DROP_UNREADABLE`].
    pub drop: Option<(&'a std::path::Path, Option<&'a str>)>,
}

/// Free space on the database's filesystem, as measured for [`tick_measured`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DiskSpace {
    /// Bytes available to the daemon.
    pub free_bytes: u64,
    /// Bytes it should have: below this the alert fires.
    pub needed_bytes: u64,
}

/// Default `max_p` of trend rules: the usual 5 % significance level.
pub const DEFAULT_MAX_P: f64 = 0.05;
/// Default `min_epochs` of trend rules. With n = 5 the smallest two-sided Mann–Kendall p (all
/// pairs concordant, continuity-corrected normal approximation) is 0.028, with n = 4 it is 0.089:
/// below 5 epochs no trend can pass p ≤ 0.05 at all, and 6 leaves room for one discordant pair.
pub const DEFAULT_MIN_EPOCHS: usize = 6;

/// Alert level.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, Default,
)]
#[serde(rename_all = "lowercase")]
pub enum Level {
    /// Worth a look: goes to the warning recipients.
    #[default]
    Warning,
    /// Act now: goes to the alarm recipients.
    Alarm,
}

impl Level {
    /// `warning` or `alarm`.
    pub fn name(self) -> &'static str {
        match self {
            Level::Warning => "warning",
            Level::Alarm => "alarm",
        }
    }
}

impl fmt::Display for Level {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

pub use crate::cluster::compare::Metric;

/// What a rule looks at: a metric versus the reference, versus the previous epoch, or its trend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum RuleMetric {
    /// `<metric>`: the current epoch versus the reference.
    Reference(Metric),
    /// `step:<metric>`: the current epoch versus the previous accepted one.
    Step(Metric),
    /// `trend:<metric>`: the Sen slope per year of the metric versus the reference.
    Trend(Metric),
}

impl RuleMetric {
    /// The underlying metric.
    pub fn metric(self) -> Metric {
        match self {
            RuleMetric::Reference(m) | RuleMetric::Step(m) | RuleMetric::Trend(m) => m,
        }
    }

    /// Unit of the compared value: `m`, `gon`, `m/year` or `gon/year`.
    pub fn unit(self) -> String {
        match self {
            RuleMetric::Trend(m) => format!("{}/year", m.unit()),
            other => other.metric().unit().to_string(),
        }
    }
}

impl fmt::Display for RuleMetric {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RuleMetric::Reference(m) => write!(f, "{m}"),
            RuleMetric::Step(m) => write!(f, "step:{m}"),
            RuleMetric::Trend(m) => write!(f, "trend:{m}"),
        }
    }
}

impl std::str::FromStr for RuleMetric {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (wrap, name): (fn(Metric) -> RuleMetric, &str) =
            if let Some(rest) = s.strip_prefix("step:") {
                (RuleMetric::Step, rest)
            } else if let Some(rest) = s.strip_prefix("trend:") {
                (RuleMetric::Trend, rest)
            } else {
                (RuleMetric::Reference, s)
            };
        Metric::parse(name).map(wrap).ok_or_else(|| {
            format!(
                "unknown metric {s:?}: use change_n, angle, offset, tilt_u or tilt_v, optionally prefixed by step: or trend:"
            )
        })
    }
}

impl TryFrom<String> for RuleMetric {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        s.parse()
    }
}

impl From<RuleMetric> for String {
    fn from(m: RuleMetric) -> String {
        m.to_string()
    }
}

/// One `[[structure.rule]]` as written in the config file (raw, not yet validated).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RuleConfig {
    /// Rule id, unique within the structure; default `<level>:<metric>` (e.g.
    /// `warning:change_n`). Alert states are keyed by it, so renaming a rule starts it afresh.
    #[serde(default)]
    pub name: Option<String>,
    /// `change_n | angle | offset | tilt_u | tilt_v`, or `step:<metric>`, or `trend:<metric>`.
    pub metric: String,
    /// `warning` or `alarm`.
    pub level: Level,
    /// Limit: metres for change_n/offset, gon for angle/tilts, per year for trends.
    pub above: f64,
    /// Hysteresis: a firing alert resolves below this (default: `above`).
    #[serde(default)]
    pub clear_below: Option<f64>,
    /// Consecutive epochs over the limit before firing (default 1).
    #[serde(default)]
    pub persistence: Option<u32>,
    /// Minimum time from the first epoch over the limit before firing, e.g. `"30d"`.
    #[serde(default)]
    pub min_duration: Option<String>,
    /// Also require the comparison to be significant (not for trend rules).
    #[serde(default)]
    pub require_significant: bool,
    /// Trend rules: Mann–Kendall p-value at most this (default 0.05).
    #[serde(default)]
    pub max_p: Option<f64>,
    /// Trend rules: at least this many epochs (default 6).
    #[serde(default)]
    pub min_epochs: Option<usize>,
    /// Remind while firing and unacknowledged, every this long, e.g. `"1d"`.
    #[serde(default)]
    pub repeat_every: Option<String>,
}

/// A validated rule.
#[derive(Debug, Clone, PartialEq)]
pub struct Rule {
    /// Unique id within the structure (the alert states' key).
    pub id: String,
    /// What is compared.
    pub metric: RuleMetric,
    /// Level of the alert.
    pub level: Level,
    /// Limit, in the metric's unit (see [`RuleMetric::unit`]).
    pub above: f64,
    /// Resolve below this, same unit; `clear_below ≤ above`.
    pub clear_below: f64,
    /// Consecutive epochs over the limit before firing, ≥ 1.
    pub persistence: u32,
    /// Minimum time from the first epoch over the limit (acquisition times) before firing.
    pub min_duration: TimeDelta,
    /// Also require the comparison's significance.
    pub require_significant: bool,
    /// Trend rules: maximum Mann–Kendall p.
    pub max_p: f64,
    /// Trend rules: minimum number of epochs.
    pub min_epochs: usize,
    /// Reminder period while firing and unacknowledged.
    pub repeat_every: Option<TimeDelta>,
}

fn to_delta(d: Duration, k: &str) -> Result<TimeDelta, ConfigError> {
    TimeDelta::from_std(d).map_err(|e| ConfigError::new(k, format!("duration out of range: {e}")))
}

impl RuleConfig {
    /// Validates the rule; `at` is its key path (e.g. `structure[0].rule[2]`), named in errors.
    pub fn validate(&self, at: &str) -> Result<Rule, ConfigError> {
        let metric: RuleMetric = self
            .metric
            .parse()
            .map_err(|e| ConfigError::new(key(at, "metric"), e))?;
        let is_trend = matches!(metric, RuleMetric::Trend(_));
        if !(self.above.is_finite() && self.above > 0.0) {
            return Err(ConfigError::new(
                key(at, "above"),
                format!("must be a finite number > 0, got {}", self.above),
            ));
        }
        let clear_below = self.clear_below.unwrap_or(self.above);
        if !(clear_below.is_finite() && clear_below >= 0.0 && clear_below <= self.above) {
            return Err(ConfigError::new(
                key(at, "clear_below"),
                format!(
                    "must be between 0 and above = {}, got {clear_below}",
                    self.above
                ),
            ));
        }
        let persistence = self.persistence.unwrap_or(1);
        if persistence == 0 {
            return Err(ConfigError::new(
                key(at, "persistence"),
                "must be at least 1 (epochs over the limit before firing)",
            ));
        }
        let min_duration =
            match parse_duration_key(self.min_duration.as_deref(), at, "min_duration")? {
                Some(d) => to_delta(d, &key(at, "min_duration"))?,
                None => TimeDelta::zero(),
            };
        if is_trend && self.require_significant {
            return Err(ConfigError::new(
                key(at, "require_significant"),
                "not applicable to trend rules (their significance is max_p)",
            ));
        }
        if !is_trend && self.max_p.is_some() {
            return Err(ConfigError::new(
                key(at, "max_p"),
                format!("only for trend:<metric> rules, this rule's metric is {metric}"),
            ));
        }
        if !is_trend && self.min_epochs.is_some() {
            return Err(ConfigError::new(
                key(at, "min_epochs"),
                format!("only for trend:<metric> rules, this rule's metric is {metric}"),
            ));
        }
        let max_p = self.max_p.unwrap_or(DEFAULT_MAX_P);
        if !(max_p > 0.0 && max_p <= 1.0) {
            return Err(ConfigError::new(
                key(at, "max_p"),
                format!("must be in (0, 1], got {max_p}"),
            ));
        }
        let min_epochs = self.min_epochs.unwrap_or(DEFAULT_MIN_EPOCHS);
        if min_epochs < crate::trend::MIN_EPOCHS {
            return Err(ConfigError::new(
                key(at, "min_epochs"),
                format!(
                    "must be at least {} (Mann–Kendall needs them), got {min_epochs}",
                    crate::trend::MIN_EPOCHS
                ),
            ));
        }
        let repeat_every =
            match parse_duration_key(self.repeat_every.as_deref(), at, "repeat_every")? {
                Some(d) if d.is_zero() => {
                    return Err(ConfigError::new(key(at, "repeat_every"), "must be > 0"));
                }
                Some(d) => Some(to_delta(d, &key(at, "repeat_every"))?),
                None => None,
            };
        let id = match &self.name {
            Some(n) if n.trim().is_empty() => {
                return Err(ConfigError::new(key(at, "name"), "must not be empty"));
            }
            Some(n) if n.starts_with("system:") => {
                return Err(ConfigError::new(
                    key(at, "name"),
                    format!("{n:?}: the prefix system: is reserved for system alerts"),
                ));
            }
            Some(n) => n.clone(),
            None => format!("{}:{metric}", self.level),
        };
        Ok(Rule {
            id,
            metric,
            level: self.level,
            above: self.above,
            clear_below,
            persistence,
            min_duration,
            require_significant: self.require_significant,
            max_p,
            min_epochs,
            repeat_every,
        })
    }
}

/// Validates a structure's rules (`at` = the structure's key, e.g. `structure[0]`); rule `i` is
/// `at.rule[i]` in errors. Rule ids must be unique.
pub fn validate_rules(rules: &[RuleConfig], at: &str) -> Result<Vec<Rule>, ConfigError> {
    let mut out: Vec<Rule> = Vec::with_capacity(rules.len());
    for (i, r) in rules.iter().enumerate() {
        let here = key(at, &format!("rule[{i}]"));
        let rule = r.validate(&here)?;
        if let Some(j) = out.iter().position(|o| o.id == rule.id) {
            return Err(ConfigError::new(
                key(&here, "name"),
                format!(
                    "rule id {:?} is also rule[{j}]'s: give one of them a distinct name",
                    rule.id
                ),
            ));
        }
        out.push(rule);
    }
    Ok(out)
}

/// Everything the evaluation needs to know about one structure's configuration.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct StructureRules {
    /// Structure name.
    pub structure: String,
    /// Validated rules, in config order.
    pub rules: Vec<Rule>,
    /// Field ids known to be stable.
    pub control_fields: Vec<String>,
    /// An accepted epoch is expected at least this often.
    pub expect_every: Option<TimeDelta>,
    /// Level of [`SYSTEM_IMPLAUSIBLE_CHANGE`] (`implausible_change` in the structure's
    /// configuration; alarm by default).
    pub implausible_level: Level,
    /// Level of [`SYSTEM_FIELD_UNUSABLE`] (`unusable_field` in the structure's configuration;
    /// warning by default).
    pub unusable_level: Level,
}

/// How an epoch's processing ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "outcome", rename_all = "snake_case")]
pub enum EpochOutcome {
    /// Processed: its field results are the inputs.
    Accepted,
    /// Processing failed.
    Failed {
        /// Why.
        reason: String,
    },
    /// The file was moved to quarantine.
    Quarantined {
        /// Why.
        reason: String,
    },
}

/// One field's numbers in one epoch.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldInput {
    /// Field id.
    pub field: String,
    /// The field's comparison status in the previous accepted epoch (`None`: first epoch).
    pub previous_status: Option<FieldStatus>,
    /// Current epoch versus the reference.
    pub vs_reference: FieldComparison,
    /// Current epoch versus the previous accepted epoch (`None`: there is none).
    pub vs_previous: Option<FieldComparison>,
    /// Trend statistics per metric (of the values versus the reference, over all epochs).
    pub trends: BTreeMap<Metric, TrendStats>,
}

/// One epoch's inputs to [`evaluate`].
#[derive(Debug, Clone, PartialEq)]
pub struct EpochInput {
    /// The epoch's id in the store.
    pub epoch_id: i64,
    /// Acquisition time (what `min_duration` is measured in).
    pub acquired_at: DateTime<Utc>,
    /// Accepted, failed or quarantined.
    pub outcome: EpochOutcome,
    /// Per-field inputs (empty unless accepted).
    pub fields: Vec<FieldInput>,
}

/// Phase of one alert.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Under the limit.
    #[default]
    Inactive,
    /// Over the limit, not yet long enough.
    Pending,
    /// Firing.
    Firing,
    /// Was firing, dropped below `clear_below`.
    Resolved,
}

impl Phase {
    /// The snake_case name.
    pub fn name(self) -> &'static str {
        match self {
            Phase::Inactive => "inactive",
            Phase::Pending => "pending",
            Phase::Firing => "firing",
            Phase::Resolved => "resolved",
        }
    }
}

/// Who acknowledged an alert, when, and why.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ack {
    /// Who.
    pub who: String,
    /// When.
    pub at: DateTime<Utc>,
    /// Free text.
    pub note: String,
}

/// A silence: matching transitions are recorded but not notified.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Silence {
    /// Structure silenced.
    pub structure: String,
    /// Only this field (`None`: every field, and the structure's system alerts).
    pub field: Option<String>,
    /// Only this rule metric (`None`: every metric, and system alerts).
    pub metric: Option<RuleMetric>,
    /// Start (inclusive).
    pub from: DateTime<Utc>,
    /// End (exclusive).
    pub until: DateTime<Utc>,
    /// Who set it.
    pub who: String,
    /// Why.
    pub reason: String,
}

impl Silence {
    /// True when this silence covers an alert of `structure`/`field`/`metric` at `at`.
    /// A field- or metric-restricted silence never covers structure-level system alerts.
    pub fn covers(
        &self,
        structure: &str,
        field: Option<&str>,
        metric: Option<RuleMetric>,
        at: DateTime<Utc>,
    ) -> bool {
        self.structure == structure
            && self.from <= at
            && at < self.until
            && match &self.field {
                None => true,
                Some(f) => field == Some(f.as_str()),
            }
            && match self.metric {
                None => true,
                Some(m) => metric == Some(m),
            }
    }
}

/// The stored state of one alert (structure, field, rule).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AlertState {
    /// Structure name.
    pub structure: String,
    /// Field id; `None` for structure-level system alerts.
    pub field: Option<String>,
    /// Rule id, or a `system:` id.
    pub alert: String,
    /// The rule's metric (`None` for system alerts).
    pub metric: Option<RuleMetric>,
    /// The rule's level.
    pub level: Level,
    /// Current phase.
    pub phase: Phase,
    /// Consecutive epochs over the limit in the current streak.
    pub over_count: u32,
    /// Acquisition time of the first epoch of the current streak over the limit.
    pub first_over_at: Option<DateTime<Utc>>,
    /// Evaluation time at which the current phase began.
    pub since: Option<DateTime<Utc>>,
    /// Last observed value (in the rule's unit; magnitude for signed metrics).
    pub last_value: Option<f64>,
    /// Epoch of the last observation.
    pub last_epoch_id: Option<i64>,
    /// Evaluation time of the last notified transition of the current episode (reset when the
    /// alert starts firing again).
    pub last_notified_at: Option<DateTime<Utc>>,
    /// Acknowledgement of the current firing or pending streak (cleared on resolution and on
    /// cancellation).
    pub acknowledged: Option<Ack>,
}

impl AlertState {
    fn new(
        structure: &str,
        field: Option<&str>,
        alert: &str,
        metric: Option<RuleMetric>,
        level: Level,
    ) -> Self {
        Self {
            structure: structure.to_string(),
            field: field.map(str::to_string),
            alert: alert.to_string(),
            metric,
            level,
            phase: Phase::Inactive,
            over_count: 0,
            first_over_at: None,
            since: None,
            last_value: None,
            last_epoch_id: None,
            last_notified_at: None,
            acknowledged: None,
        }
    }
}

/// What happened to an alert.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TransitionKind {
    /// Went over the limit; not firing yet (recorded only).
    Pending,
    /// Pending, then back under the limit before firing (recorded only).
    Cancelled,
    /// Started firing (new).
    Firing,
    /// An alarm started firing over a firing warning on the same field and metric.
    Escalated,
    /// Still firing and unacknowledged: reminder.
    Reminder,
    /// Stopped firing.
    Resolved,
    /// Acknowledged by a person (recorded only).
    Acknowledged,
    /// A one-off system event (failed epoch; repeated control-field movement).
    Event,
    /// The rule of a firing alert is no longer in the configuration (removed, or renamed): the
    /// alert ends without a measurement saying so. Its state becomes resolved.
    Retired,
}

impl TransitionKind {
    /// True for the kinds that an email reports (unless silenced).
    pub fn notifies(self) -> bool {
        matches!(
            self,
            TransitionKind::Firing
                | TransitionKind::Escalated
                | TransitionKind::Reminder
                | TransitionKind::Resolved
                | TransitionKind::Event
                | TransitionKind::Retired
        )
    }

    /// The snake_case name.
    pub fn name(self) -> &'static str {
        match self {
            TransitionKind::Pending => "pending",
            TransitionKind::Cancelled => "cancelled",
            TransitionKind::Firing => "firing",
            TransitionKind::Escalated => "escalated",
            TransitionKind::Reminder => "reminder",
            TransitionKind::Resolved => "resolved",
            TransitionKind::Acknowledged => "acknowledged",
            TransitionKind::Event => "event",
            TransitionKind::Retired => "retired",
        }
    }
}

/// One recorded change of an alert (a row in the store; the notified ones make the email).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Transition {
    /// Structure name.
    pub structure: String,
    /// Field id (`None`: structure-level).
    pub field: Option<String>,
    /// Rule id or `system:` id.
    pub alert: String,
    /// The rule's metric (`None` for system alerts).
    pub metric: Option<RuleMetric>,
    /// Level.
    pub level: Level,
    /// What happened.
    pub kind: TransitionKind,
    /// Phase before.
    pub from: Phase,
    /// Phase after.
    pub to: Phase,
    /// Observed value in the rule's unit (magnitude for signed metrics).
    pub value: Option<f64>,
    /// The rule's limit.
    pub above: Option<f64>,
    /// The rule's clear level.
    pub clear_below: Option<f64>,
    /// Epoch that caused it (`None`: time-driven, from [`tick`] or an acknowledgement).
    pub epoch_id: Option<i64>,
    /// Evaluation time.
    pub at: DateTime<Utc>,
    /// True when an email must report it.
    pub notify: bool,
    /// The silence that suppressed its notification (`who: reason`).
    pub silenced_by: Option<String>,
    /// Human-readable explanation.
    pub message: String,
}

/// Output of [`evaluate`] and [`tick`].
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Evaluation {
    /// Every state of the structure after the evaluation, sorted by (field, alert).
    pub states: Vec<AlertState>,
    /// Transitions in the order they happened.
    pub transitions: Vec<Transition>,
}

type StateKey = (Option<String>, String);

struct Machine<'a> {
    rules: &'a StructureRules,
    states: BTreeMap<StateKey, AlertState>,
    others: Vec<AlertState>,
    transitions: Vec<Transition>,
    now: DateTime<Utc>,
}

impl<'a> Machine<'a> {
    fn new(rules: &'a StructureRules, previous: &[AlertState], now: DateTime<Utc>) -> Self {
        let mut states = BTreeMap::new();
        let mut others = Vec::new();
        for s in previous {
            if s.structure == rules.structure {
                states.insert((s.field.clone(), s.alert.clone()), s.clone());
            } else {
                // Not ours: passed through untouched.
                others.push(s.clone());
            }
        }
        Self {
            rules,
            states,
            others,
            transitions: Vec::new(),
            now,
        }
    }

    fn state(&self, field: Option<&str>, alert: &str) -> Option<&AlertState> {
        self.states
            .get(&(field.map(str::to_string), alert.to_string()))
    }

    fn phase(&self, field: Option<&str>, alert: &str) -> Phase {
        self.state(field, alert)
            .map_or(Phase::Inactive, |s| s.phase)
    }

    /// Ends the alerts of rules that are no longer configured (removed, or renamed: a rule's
    /// id is its `name`, or its level and metric): a firing one with a [`TransitionKind::Retired`]
    /// transition, which is told, a pending one cancelled (recorded only). Otherwise they would
    /// stay firing in every email and heartbeat for good, with nothing able to resolve them.
    fn retire_removed_rules(&mut self, epoch_id: Option<i64>) {
        let gone: Vec<StateKey> = self
            .states
            .iter()
            .filter(|(k, s)| {
                !k.1.starts_with("system:")
                    && matches!(s.phase, Phase::Pending | Phase::Firing)
                    && !self.rules.rules.iter().any(|r| r.id == k.1)
            })
            .map(|(k, _)| k.clone())
            .collect();
        for k in gone {
            let Some(st) = self.states.get_mut(&k) else {
                continue;
            };
            let from = st.phase;
            let kind = if from == Phase::Firing {
                TransitionKind::Retired
            } else {
                TransitionKind::Cancelled
            };
            st.phase = Phase::Resolved;
            st.since = Some(self.now);
            st.over_count = 0;
            st.acknowledged = None;
            let message = format!(
                "{} {}: the rule is no longer in the configuration; its alert ends here \
                 without a measurement saying so (last value {})",
                k.1,
                field_label(k.0.as_deref()),
                match (st.last_value, st.metric) {
                    (Some(v), Some(m)) => fmt_value(v, m),
                    _ => "unknown".to_string(),
                }
            );
            let t = Transition {
                structure: self.rules.structure.clone(),
                field: k.0.clone(),
                alert: k.1.clone(),
                metric: st.metric,
                level: st.level,
                kind,
                from,
                to: Phase::Resolved,
                value: st.last_value,
                above: None,
                clear_below: None,
                epoch_id,
                at: self.now,
                notify: kind.notifies(),
                silenced_by: None,
                message,
            };
            self.transitions.push(t);
        }
    }

    /// Moves a system alert to `to` and records the transition (level warning).
    fn system(
        &mut self,
        field: Option<&str>,
        alert: &str,
        kind: TransitionKind,
        to: Phase,
        epoch_id: Option<i64>,
        message: String,
    ) {
        self.system_at(Level::Warning, field, alert, kind, to, epoch_id, message);
    }

    /// [`Machine::system`] at a given level.
    #[allow(clippy::too_many_arguments)]
    fn system_at(
        &mut self,
        level: Level,
        field: Option<&str>,
        alert: &str,
        kind: TransitionKind,
        to: Phase,
        epoch_id: Option<i64>,
        message: String,
    ) {
        let st = self
            .states
            .entry((field.map(str::to_string), alert.to_string()))
            .or_insert_with(|| AlertState::new(&self.rules.structure, field, alert, None, level));
        // The level follows the configuration if it was edited.
        st.level = level;
        let from = st.phase;
        if from != to {
            st.phase = to;
            st.since = Some(self.now);
            if to == Phase::Firing {
                // A new episode: nothing of it has been told yet (see `reminders`).
                st.last_notified_at = None;
            }
        }
        if to == Phase::Resolved {
            st.acknowledged = None;
        }
        st.last_epoch_id = epoch_id.or(st.last_epoch_id);
        self.transitions.push(Transition {
            structure: self.rules.structure.clone(),
            field: field.map(str::to_string),
            alert: alert.to_string(),
            metric: None,
            level,
            kind,
            from,
            to,
            value: None,
            above: None,
            clear_below: None,
            epoch_id,
            at: self.now,
            notify: kind.notifies(),
            silenced_by: None,
            message,
        });
    }

    /// Reminders for firing, unacknowledged states that got no transition in this evaluation.
    fn reminders(&mut self, silences: &[Silence], epoch_id: Option<i64>) {
        let touched: Vec<StateKey> = self
            .transitions
            .iter()
            .map(|t| (t.field.clone(), t.alert.clone()))
            .collect();
        let mut due = Vec::new();
        for (k, s) in &self.states {
            if s.phase != Phase::Firing || s.acknowledged.is_some() || touched.contains(k) {
                continue;
            }
            // A warning under a firing alarm on the same field and metric is not reminded:
            // the alarm's reminders carry the news.
            let outranked = s.metric.is_some()
                && self.states.values().any(|o| {
                    o.field == s.field
                        && o.metric == s.metric
                        && o.level > s.level
                        && o.phase == Phase::Firing
                });
            if outranked {
                continue;
            }
            let silenced = silences
                .iter()
                .any(|x| x.covers(&s.structure, s.field.as_deref(), s.metric, self.now));
            if silenced {
                continue;
            }
            let repeat = self
                .rules
                .rules
                .iter()
                .find(|r| r.id == s.alert)
                .and_then(|r| r.repeat_every);
            let is_due = match (s.last_notified_at, repeat) {
                // Its firing was silenced and no silence covers it now: tell once.
                (None, _) => true,
                (Some(last), Some(r)) => self.now - last >= r,
                (Some(_), None) => false,
            };
            if is_due {
                due.push(k.clone());
            }
        }
        for k in due {
            let Some(s) = self.states.get(&k) else {
                continue;
            };
            let since = s.first_over_at.or(s.since).map_or_else(String::new, |t| {
                format!(", over the limit since {}", fmt_time(t))
            });
            let what = match s.metric {
                Some(m) => format!(
                    "{} {} still firing: last {}{}",
                    s.alert,
                    field_label(s.field.as_deref()),
                    s.last_value
                        .map_or_else(|| "n/a".to_string(), |v| fmt_value(v, m)),
                    since
                ),
                None => format!(
                    "{} {} still firing{}",
                    s.alert,
                    field_label(s.field.as_deref()),
                    since
                ),
            };
            let rule = self.rules.rules.iter().find(|r| r.id == s.alert);
            self.transitions.push(Transition {
                structure: s.structure.clone(),
                field: s.field.clone(),
                alert: s.alert.clone(),
                metric: s.metric,
                level: s.level,
                kind: TransitionKind::Reminder,
                from: Phase::Firing,
                to: Phase::Firing,
                value: s.last_value,
                above: rule.map(|r| r.above),
                clear_below: rule.map(|r| r.clear_below),
                epoch_id,
                at: self.now,
                notify: true,
                silenced_by: None,
                message: what,
            });
        }
    }

    /// Applies silences to the transitions and stamps `last_notified_at`.
    fn finish(mut self, silences: &[Silence]) -> Evaluation {
        for t in &mut self.transitions {
            if !t.notify {
                continue;
            }
            if let Some(s) = silences
                .iter()
                .find(|s| s.covers(&t.structure, t.field.as_deref(), t.metric, t.at))
            {
                t.notify = false;
                t.silenced_by = Some(format!("{}: {}", s.who, s.reason));
            } else if let Some(st) = self.states.get_mut(&(t.field.clone(), t.alert.clone())) {
                st.last_notified_at = Some(t.at);
            }
        }
        let mut states: Vec<AlertState> = self.states.into_values().collect();
        states.extend(self.others);
        Evaluation {
            states,
            transitions: self.transitions,
        }
    }
}

fn fmt_time(t: DateTime<Utc>) -> String {
    t.format("%Y-%m-%d %H:%M").to_string()
}

/// A span in the largest whole unit that keeps it non-zero (days, hours, minutes, seconds):
/// `expect_every` is days in service and seconds in tests, and "0 days" would say nothing.
/// A span as a reader says it, in its largest whole unit (`3 days`, `1 hour`, `10 minutes`).
pub(crate) fn fmt_span(d: TimeDelta) -> String {
    let s = d.num_seconds().max(0);
    let (n, unit) = if s >= 86_400 {
        (s / 86_400, "day")
    } else if s >= 3600 {
        (s / 3600, "hour")
    } else if s >= 60 {
        (s / 60, "minute")
    } else {
        (s, "second")
    };
    if n == 1 {
        format!("1 {unit}")
    } else {
        format!("{n} {unit}s")
    }
}

fn field_label(field: Option<&str>) -> String {
    field.map_or_else(String::new, |f| format!("on field {f}"))
}

/// Formats a value in a rule metric's unit with enough digits for millimetres / milligon.
pub fn fmt_value(v: f64, m: RuleMetric) -> String {
    format!("{v:.4} {}", m.unit())
}

/// An observation of one rule on one field.
struct Obs {
    /// Compared value (magnitude for signed metrics).
    value: f64,
    /// Over the limit (with significance and the trend gate).
    over: bool,
    /// Why it is not over although the value is (for messages).
    gate: Option<String>,
}

fn observe(rule: &Rule, f: &FieldInput) -> Option<Obs> {
    let mag = |m: Metric, v: f64| if m.signed() { v.abs() } else { v };
    match rule.metric {
        RuleMetric::Reference(m) | RuleMetric::Step(m) => {
            let c = match rule.metric {
                RuleMetric::Step(_) => f.vs_previous.as_ref()?,
                _ => &f.vs_reference,
            };
            if !c.status.usable() {
                return None;
            }
            let v = m.of(c);
            if !v.is_finite() {
                return None;
            }
            // A chi² that could not be computed (singular covariance, NaN inputs) says nothing
            // about significance: not "below", which would cancel a pending streak.
            if rule.require_significant && !c.chi2.is_finite() {
                return None;
            }
            let value = mag(m, v);
            let over_limit = value > rule.above;
            let gate = (over_limit && rule.require_significant && !c.significant).then(|| {
                format!(
                    "not significant (chi2 {:.2} <= {:.2})",
                    c.chi2,
                    crate::cluster::compare::CHI2_3_95
                )
            });
            Some(Obs {
                value,
                over: over_limit && gate.is_none(),
                gate,
            })
        }
        RuleMetric::Trend(m) => {
            let t = f.trends.get(&m)?;
            if t.status != TrendStatus::Ok || t.n < rule.min_epochs {
                return None;
            }
            let slope = t.sen_slope_per_year;
            if !slope.is_finite() {
                return None;
            }
            let value = mag(m, slope);
            let over_limit = value > rule.above;
            let p_ok = t.mk_p.is_finite() && t.mk_p <= rule.max_p;
            let gate = (over_limit && !p_ok)
                .then(|| format!("Mann–Kendall p {:.3} > max_p {}", t.mk_p, rule.max_p));
            Some(Obs {
                value,
                over: over_limit && p_ok,
                gate,
            })
        }
    }
}

/// Advances the deformation states of one accepted epoch on `m` (which it mutates).
/// True when both epochs fitted the field but their comparison failed a plausibility check
/// (ALGORITHM.md step 8): a comparison that was computed (its centroid distance is a number)
/// and still has status `error`. A field that could not be compared (no data, rejected) has
/// no computed numbers.
pub fn implausible(c: &FieldComparison) -> bool {
    c.status == FieldStatus::Error && c.centroid_distance_m.is_finite()
}

/// [`SYSTEM_IMPLAUSIBLE_CHANGE`] for every field of an accepted epoch.
fn implausible_changes(m: &mut Machine<'_>, input: &EpochInput) {
    let level = m.rules.implausible_level;
    for f in &input.fields {
        let c = &f.vs_reference;
        let phase = m.phase(Some(&f.field), SYSTEM_IMPLAUSIBLE_CHANGE);
        if implausible(c) {
            if phase != Phase::Firing {
                m.system_at(
                    level,
                    Some(&f.field),
                    SYSTEM_IMPLAUSIBLE_CHANGE,
                    TransitionKind::Firing,
                    Phase::Firing,
                    Some(input.epoch_id),
                    format!(
                        "field {}: both scans fit the field well, but the change cannot be \
                         believed ({}; change N {:.3} m, centroid moved {:.3} m, angle {:.3} gon). \
                         Either the structure moved this much here (inspect it) or the scan is \
                         misregistered or covers the field differently",
                        f.field, c.reason, c.change_n_m, c.centroid_distance_m, c.angle_gon
                    ),
                );
            } else if let Some(st) = m
                .states
                .get_mut(&(Some(f.field.clone()), SYSTEM_IMPLAUSIBLE_CHANGE.to_string()))
            {
                st.last_epoch_id = Some(input.epoch_id);
                st.level = level;
            }
        } else if phase == Phase::Firing && c.status.usable() {
            m.system_at(
                level,
                Some(&f.field),
                SYSTEM_IMPLAUSIBLE_CHANGE,
                TransitionKind::Resolved,
                Phase::Resolved,
                Some(input.epoch_id),
                format!(
                    "field {}: the change is plausible again ({}, change N {:.3} m)",
                    f.field,
                    c.status.name(),
                    c.change_n_m
                ),
            );
        }
    }
}

fn deformation(m: &mut Machine<'_>, input: &EpochInput) {
    implausible_changes(m, input);
    let before: BTreeMap<StateKey, Phase> =
        m.states.iter().map(|(k, s)| (k.clone(), s.phase)).collect();
    let first_new = m.transitions.len();
    for f in &input.fields {
        if !f.vs_reference.status.usable() {
            continue;
        }
        for rule in &m.rules.rules {
            let Some(obs) = observe(rule, f) else {
                continue;
            };
            let k = (Some(f.field.clone()), rule.id.clone());
            if !obs.over && !m.states.contains_key(&k) {
                // Never over the limit: no state to keep.
                continue;
            }
            let st = m.states.entry(k).or_insert_with(|| {
                AlertState::new(
                    &m.rules.structure,
                    Some(&f.field),
                    &rule.id,
                    Some(rule.metric),
                    rule.level,
                )
            });
            let from = st.phase;
            st.last_value = Some(obs.value);
            st.last_epoch_id = Some(input.epoch_id);
            // The level and metric follow the config if it was edited.
            st.level = rule.level;
            st.metric = Some(rule.metric);
            let value_text = fmt_value(obs.value, rule.metric);
            let mut kind = None;
            let mut message = String::new();
            match from {
                Phase::Inactive | Phase::Resolved | Phase::Pending => {
                    if obs.over {
                        if from == Phase::Pending {
                            st.over_count = st.over_count.saturating_add(1);
                        } else {
                            st.over_count = 1;
                            st.first_over_at = Some(input.acquired_at);
                        }
                        let first = st.first_over_at.unwrap_or(input.acquired_at);
                        let elapsed = input.acquired_at - first;
                        let ready =
                            st.over_count >= rule.persistence && elapsed >= rule.min_duration;
                        if ready {
                            st.phase = Phase::Firing;
                            // A new episode: nothing of it has been told yet, whatever was
                            // told of earlier ones (a silenced firing is told once the
                            // silence ends, see `reminders`).
                            st.last_notified_at = None;
                            kind = Some(TransitionKind::Firing);
                            message = format!(
                                "{} {}: {value_text} > {} ({} epoch(s) over the limit since {})",
                                rule.metric,
                                field_label(Some(&f.field)),
                                fmt_value(rule.above, rule.metric),
                                st.over_count,
                                fmt_time(first)
                            );
                        } else if from != Phase::Pending {
                            st.phase = Phase::Pending;
                            kind = Some(TransitionKind::Pending);
                            message = format!(
                                "{} {}: {value_text} > {}, pending ({} of {} epochs, {} of {} days)",
                                rule.metric,
                                field_label(Some(&f.field)),
                                fmt_value(rule.above, rule.metric),
                                st.over_count,
                                rule.persistence,
                                elapsed.num_days(),
                                rule.min_duration.num_days()
                            );
                        }
                    } else if from == Phase::Pending {
                        st.phase = Phase::Inactive;
                        st.over_count = 0;
                        st.first_over_at = None;
                        // The acknowledgement was of this streak; a later one is news.
                        st.acknowledged = None;
                        kind = Some(TransitionKind::Cancelled);
                        message = format!(
                            "{} {}: {value_text} back under the limit before firing{}",
                            rule.metric,
                            field_label(Some(&f.field)),
                            obs.gate
                                .as_ref()
                                .map_or_else(String::new, |g| format!(" ({g})"))
                        );
                    }
                }
                Phase::Firing => {
                    if obs.value < rule.clear_below {
                        st.phase = Phase::Resolved;
                        st.over_count = 0;
                        st.first_over_at = None;
                        st.acknowledged = None;
                        kind = Some(TransitionKind::Resolved);
                        message = format!(
                            "{} {}: {value_text} < {}: resolved",
                            rule.metric,
                            field_label(Some(&f.field)),
                            fmt_value(rule.clear_below, rule.metric)
                        );
                    } else if obs.over {
                        st.over_count = st.over_count.saturating_add(1);
                    }
                }
            }
            if let Some(kind) = kind {
                if st.phase != from {
                    st.since = Some(m.now);
                }
                m.transitions.push(Transition {
                    structure: m.rules.structure.clone(),
                    field: Some(f.field.clone()),
                    alert: rule.id.clone(),
                    metric: Some(rule.metric),
                    level: rule.level,
                    kind,
                    from,
                    to: st.phase,
                    value: Some(obs.value),
                    above: Some(rule.above),
                    clear_below: Some(rule.clear_below),
                    epoch_id: Some(input.epoch_id),
                    at: m.now,
                    notify: kind.notifies(),
                    silenced_by: None,
                    message,
                });
            }
        }
    }
    // Escalation: a new firing over a lower-level alert on the same field and metric that was
    // firing before this epoch and still is.
    for i in first_new..m.transitions.len() {
        let t = &m.transitions[i];
        if t.kind != TransitionKind::Firing {
            continue;
        }
        let lower = m.states.iter().find(|(k, s)| {
            s.field == t.field
                && s.metric == t.metric
                && s.level < t.level
                && s.phase == Phase::Firing
                && before.get(*k) == Some(&Phase::Firing)
        });
        if let Some((_, s)) = lower {
            let note = format!(" (escalated from {} {})", s.level, s.alert);
            let t = &mut m.transitions[i];
            t.kind = TransitionKind::Escalated;
            t.message.push_str(&note);
        }
    }
}

/// Why a control field counts as moved, if it does.
fn control_moved(rules: &StructureRules, f: &FieldInput) -> Option<String> {
    let c = &f.vs_reference;
    if !c.status.usable() {
        return None;
    }
    // Over the limit of a reference rule, not merely significant: with the default (zero)
    // registration error a stable field is "significant" at sub-millimetre noise in most real
    // epochs, and every held-back epoch would be a missed deformation alert.
    rules.rules.iter().find_map(|r| match r.metric {
        RuleMetric::Reference(m) => {
            let v = m.of(c);
            let v = if m.signed() { v.abs() } else { v };
            (v.is_finite() && v > r.above).then(|| {
                format!(
                    "{}: {} {} > {} ({})",
                    f.field,
                    m,
                    fmt_value(v, r.metric),
                    fmt_value(r.above, r.metric),
                    r.id
                )
            })
        }
        _ => None,
    })
}

/// Evaluates one epoch of one structure.
///
/// `previous` holds the structure's stored states (states of other structures are passed
/// through unchanged); `silences` the silences to apply; `now` the evaluation time (reminders,
/// silences and the `at` of every transition). A failed or quarantined epoch produces one
/// [`SYSTEM_EPOCH_FAILED`] event and changes no state.
pub fn evaluate(
    rules: &StructureRules,
    previous: &[AlertState],
    input: &EpochInput,
    silences: &[Silence],
    now: DateTime<Utc>,
) -> Evaluation {
    let mut m = Machine::new(rules, previous, now);
    m.retire_removed_rules(Some(input.epoch_id));
    let reason = match &input.outcome {
        EpochOutcome::Accepted => None,
        EpochOutcome::Failed { reason } => {
            Some(format!("epoch {} failed: {reason}", input.epoch_id))
        }
        EpochOutcome::Quarantined { reason } => {
            Some(format!("epoch {} quarantined: {reason}", input.epoch_id))
        }
    };
    if let Some(message) = reason {
        // An event: the phase stays what it was (a failure is not a state that resolves).
        let phase = m.phase(None, SYSTEM_EPOCH_FAILED);
        m.system(
            None,
            SYSTEM_EPOCH_FAILED,
            TransitionKind::Event,
            phase,
            Some(input.epoch_id),
            message,
        );
        return m.finish(silences);
    }

    // Only an accepted epoch ends an overdue alert.
    if m.phase(None, SYSTEM_OVERDUE) == Phase::Firing {
        m.system(
            None,
            SYSTEM_OVERDUE,
            TransitionKind::Resolved,
            Phase::Resolved,
            Some(input.epoch_id),
            format!(
                "epoch {} acquired {} arrived",
                input.epoch_id,
                fmt_time(input.acquired_at)
            ),
        );
    }

    let unusable_level = rules.unusable_level;
    for f in &input.fields {
        let usable = f.vs_reference.status.usable();
        let was_usable = f.previous_status.is_some_and(FieldStatus::usable);
        let phase = m.phase(Some(&f.field), SYSTEM_FIELD_UNUSABLE);
        if !usable && was_usable && phase != Phase::Firing {
            let prev = f.previous_status.map_or("?", FieldStatus::name);
            m.system_at(
                unusable_level,
                Some(&f.field),
                SYSTEM_FIELD_UNUSABLE,
                TransitionKind::Firing,
                Phase::Firing,
                Some(input.epoch_id),
                format!(
                    "field {} was {prev} and is now {}: {}",
                    f.field,
                    f.vs_reference.status.name(),
                    f.vs_reference.reason
                ),
            );
        } else if usable && phase == Phase::Firing {
            m.system_at(
                unusable_level,
                Some(&f.field),
                SYSTEM_FIELD_UNUSABLE,
                TransitionKind::Resolved,
                Phase::Resolved,
                Some(input.epoch_id),
                format!(
                    "field {} is usable again ({})",
                    f.field,
                    f.vs_reference.status.name()
                ),
            );
        }
    }

    let moved: Vec<String> = input
        .fields
        .iter()
        .filter(|f| rules.control_fields.contains(&f.field))
        .filter_map(|f| control_moved(rules, f))
        .collect();

    if moved.is_empty() {
        deformation(&mut m, input);
        if m.phase(None, SYSTEM_CONTROL_MOVED) == Phase::Firing {
            m.system(
                None,
                SYSTEM_CONTROL_MOVED,
                TransitionKind::Resolved,
                Phase::Resolved,
                Some(input.epoch_id),
                format!(
                    "control fields are stable again in epoch {}",
                    input.epoch_id
                ),
            );
        }
        m.reminders(silences, Some(input.epoch_id));
    } else {
        // Work out what the epoch would have done, only to say how much is held back.
        let mut trial = Machine::new(rules, &m.states.values().cloned().collect::<Vec<_>>(), now);
        deformation(&mut trial, input);
        let held = trial.transitions.len();
        let notifying = trial.transitions.iter().filter(|t| t.notify).count();
        // The alert goes to the people the held-back emails would have reached: its level is
        // the highest of the notifying transitions it holds back.
        let level = trial
            .transitions
            .iter()
            .filter(|t| t.notify)
            .map(|t| t.level)
            .max()
            .unwrap_or(Level::Warning);
        let (kind, to) = if m.phase(None, SYSTEM_CONTROL_MOVED) == Phase::Firing {
            (TransitionKind::Event, Phase::Firing)
        } else {
            (TransitionKind::Firing, Phase::Firing)
        };
        m.system(
            None,
            SYSTEM_CONTROL_MOVED,
            kind,
            to,
            Some(input.epoch_id),
            format!(
                "control fields moved in epoch {} ({}): the epoch is probably misregistered; \
                 its deformation alerts are held back ({held} transition(s), {notifying} to notify)",
                input.epoch_id,
                moved.join("; ")
            ),
        );
        if let Some(t) = m.transitions.last_mut() {
            t.level = level;
        }
    }
    m.finish(silences)
}

/// Time-driven checks, run periodically between epochs: the overdue alert and reminders.
///
/// `last_accepted_at` is the time the structure's last accepted epoch was processed (`None`:
/// none yet, so it cannot be overdue). Nothing resolves here: staleness is never resolution.
pub fn tick(
    rules: &StructureRules,
    previous: &[AlertState],
    last_accepted_at: Option<DateTime<Utc>>,
    silences: &[Silence],
    now: DateTime<Utc>,
) -> Evaluation {
    tick_measured(
        rules,
        previous,
        last_accepted_at,
        silences,
        now,
        &TickMeasures::default(),
    )
}

/// Fires `alert` when `d` has less free space than it needs, resolves it at 1.5 × that (so a
/// filesystem hovering at the limit does not fire and resolve at every check). `what` names
/// the space ("the database's disk", ...), `why` says what happens when it runs out.
fn space_alert(m: &mut Machine<'_>, alert: &'static str, d: DiskSpace, what: &str, why: &str) {
    let phase = m.phase(None, alert);
    let mib = |b: u64| b / (1 << 20);
    if d.free_bytes < d.needed_bytes && phase != Phase::Firing {
        m.system(
            None,
            alert,
            TransitionKind::Firing,
            Phase::Firing,
            None,
            format!(
                "{what} has {} MiB free, less than the {} MiB it needs: {why}",
                mib(d.free_bytes),
                mib(d.needed_bytes)
            ),
        );
    } else if phase == Phase::Firing
        && u128::from(d.free_bytes) * 2 >= u128::from(d.needed_bytes) * 3
    {
        m.system(
            None,
            alert,
            TransitionKind::Resolved,
            Phase::Resolved,
            None,
            format!(
                "{what} has {} MiB free again (needs {} MiB)",
                mib(d.free_bytes),
                mib(d.needed_bytes)
            ),
        );
    }
}

/// Fires [`SYSTEM_DROP_UNREADABLE`] while the drop folder `dir` has a lasting `problem`;
/// resolves it when it has none.
fn drop_alert(m: &mut Machine<'_>, dir: &std::path::Path, problem: Option<&str>) {
    let phase = m.phase(None, SYSTEM_DROP_UNREADABLE);
    match problem {
        Some(why) if phase != Phase::Firing => m.system(
            None,
            SYSTEM_DROP_UNREADABLE,
            TransitionKind::Firing,
            Phase::Firing,
            None,
            format!(
                "the drop folder {} {why}: scans dropped there are not seen, and no alarm \
                 can come from them",
                dir.display()
            ),
        ),
        None if phase == Phase::Firing => m.system(
            None,
            SYSTEM_DROP_UNREADABLE,
            TransitionKind::Resolved,
            Phase::Resolved,
            None,
            format!("the drop folder {} can be read again", dir.display()),
        ),
        _ => {}
    }
}

/// Fires [`SYSTEM_BACKUP_STALE`] when the last backup (or, without one, the start of the
/// count) is older than 1.5 × `every`; resolves it when a backup at most that old is recorded.
fn backup_alert(m: &mut Machine<'_>, b: BackupAge, now: DateTime<Utc>) {
    let phase = m.phase(None, SYSTEM_BACKUP_STALE);
    let limit = b.every + b.every / 2;
    let age = now - b.last.unwrap_or(b.since);
    if age > limit && phase != Phase::Firing {
        let message = match b.last {
            Some(t) => format!(
                "the last database backup was written {} ({} ago); one is expected every {} \
                 (`damwatch backup`, damwatch-backup.timer): without it a failed disk loses the \
                 history",
                fmt_time(t),
                fmt_span(age),
                fmt_span(b.every)
            ),
            None => format!(
                "no database backup is recorded; one is expected every {} (`damwatch backup`, \
                 damwatch-backup.timer): without it a failed disk loses the history",
                fmt_span(b.every)
            ),
        };
        m.system(
            None,
            SYSTEM_BACKUP_STALE,
            TransitionKind::Firing,
            Phase::Firing,
            None,
            message,
        );
    } else if phase == Phase::Firing
        && let Some(t) = b.last
        && age <= limit
    {
        m.system(
            None,
            SYSTEM_BACKUP_STALE,
            TransitionKind::Resolved,
            Phase::Resolved,
            None,
            format!("a database backup was written {}", fmt_time(t)),
        );
    }
}

/// [`tick`], with what was measured besides the time: the free space of the database's
/// filesystem and of the temporary directory (the directory and its space, against what the
/// structure's largest spilled scan so far needs for its temporary copy), for
/// [`SYSTEM_DISK_LOW`] and [`SYSTEM_TMP_LOW`] (fire below `needed_bytes`, resolve at 1.5 × that),
/// and the database backups, for [`SYSTEM_BACKUP_STALE`].
pub fn tick_measured(
    rules: &StructureRules,
    previous: &[AlertState],
    last_accepted_at: Option<DateTime<Utc>>,
    silences: &[Silence],
    now: DateTime<Utc>,
    measured: &TickMeasures<'_>,
) -> Evaluation {
    let (disk, tmp) = (measured.disk, measured.tmp);
    let mut m = Machine::new(rules, previous, now);
    m.retire_removed_rules(None);
    if let Some((dir, problem)) = measured.drop {
        drop_alert(&mut m, dir, problem);
    }
    if let Some(b) = measured.backup {
        backup_alert(&mut m, b, now);
    }
    if let Some(d) = disk {
        space_alert(
            &mut m,
            SYSTEM_DISK_LOW,
            d,
            "the database's disk",
            "when it is full no epoch can be stored and no alarm raised",
        );
    }
    if let Some((dir, d)) = tmp {
        space_alert(
            &mut m,
            SYSTEM_TMP_LOW,
            d,
            &format!("the temporary directory {}", dir.display()),
            "a scan as large as the largest so far (LAZ, E57 or text, decoded into a temporary \
             copy there) would wait, unprocessed, until there is room",
        );
    }
    if let (Some(every), Some(last)) = (rules.expect_every, last_accepted_at)
        && now - last > every
        && m.phase(None, SYSTEM_OVERDUE) != Phase::Firing
    {
        m.system(
            None,
            SYSTEM_OVERDUE,
            TransitionKind::Firing,
            Phase::Firing,
            None,
            format!(
                "no accepted epoch since {} (expected every {}; {} overdue)",
                fmt_time(last),
                fmt_span(every),
                fmt_span(now - last - every)
            ),
        );
    }
    m.reminders(silences, None);
    m.finish(silences)
}

/// Why an acknowledgement was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("cannot acknowledge {alert} on {structure}/{field}: it is {phase}, not firing or pending")]
pub struct AckError {
    /// Structure.
    pub structure: String,
    /// Field, or `-`.
    pub field: String,
    /// Alert id.
    pub alert: String,
    /// Its phase.
    pub phase: &'static str,
}

/// Acknowledges a firing (or pending) alert: reminders stop until it resolves. Returns the new
/// state and an `acknowledged` transition (recorded, not notified).
pub fn acknowledge(state: &AlertState, ack: Ack) -> Result<(AlertState, Transition), AckError> {
    if !matches!(state.phase, Phase::Firing | Phase::Pending) {
        return Err(AckError {
            structure: state.structure.clone(),
            field: state.field.clone().unwrap_or_else(|| "-".to_string()),
            alert: state.alert.clone(),
            phase: state.phase.name(),
        });
    }
    let mut s = state.clone();
    let t = Transition {
        structure: s.structure.clone(),
        field: s.field.clone(),
        alert: s.alert.clone(),
        metric: s.metric,
        level: s.level,
        kind: TransitionKind::Acknowledged,
        from: s.phase,
        to: s.phase,
        value: s.last_value,
        above: None,
        clear_below: None,
        epoch_id: None,
        at: ack.at,
        notify: false,
        silenced_by: None,
        message: format!("acknowledged by {}: {}", ack.who, ack.note),
    };
    s.acknowledged = Some(ack);
    Ok((s, t))
}
