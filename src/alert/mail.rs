//! The alert email: one per structure and epoch, listing every notified transition; and the
//! time-driven email (overdue, reminders between epochs), which belongs to no epoch.
//!
//! In: a [`MailInput`] (or a [`TimeMailInput`], without the epoch, the field table and the
//! pictures): the structure, the epoch, the [`Transition`]s of that epoch (only those
//! with `notify = true` are reported), the alerts still firing without a transition, a
//! [`FieldSummary`] per field for the table, and the two pictures (change-N raster, trend plot)
//! as PNG bytes or the reason they are missing. Out: a [`Composed`] mail: a lettre [`Message`]
//! with a text part and an HTML part (the HTML shows the pictures inline by Content-ID), its
//! subject, recipients and stable Message-ID.
//!
//! The Message-ID is derived from (structure, epoch id, sequence) and the sender's domain (for a
//! time-driven mail from the structure and its own sequence: [`time_message_id`]), and
//! the MIME boundaries from the Message-ID, so composing the same input twice gives the same
//! bytes: a retry after an unclear failure is recognisable as the same message.
//!
//! Recipients: the highest level among the reported transitions (resolutions aside) selects the
//! list; a mail that only reports resolutions goes to the warning list.

use std::fmt::Write as _;
use std::time::SystemTime;

use chrono::{DateTime, Utc};
use lettre::Message;
use lettre::message::header::ContentType;
use lettre::message::{Attachment, Mailbox, MultiPart, MultiPartKind, SinglePart};
use serde::{Deserialize, Serialize};

use super::rules::{AlertState, Level, Transition, TransitionKind};
use super::{ConfigError, key};
use crate::cluster::{FieldComparison, FieldStatus};
use crate::trend::{TrendStats, TrendStatus};

/// `[structure.recipients]` as written in the config file.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recipients {
    /// Addresses for warnings (and resolutions), e.g. `"Eng <eng@dam.example.org>"`.
    #[serde(default)]
    pub warning: Vec<String>,
    /// Addresses for alarms.
    #[serde(default)]
    pub alarm: Vec<String>,
}

/// Validated recipient lists; neither is empty.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecipientLists {
    /// Warning recipients.
    pub warning: Vec<Mailbox>,
    /// Alarm recipients.
    pub alarm: Vec<Mailbox>,
}

fn parse_list(list: &[String], at: &str, name: &str) -> Result<Vec<Mailbox>, ConfigError> {
    list.iter()
        .enumerate()
        .map(|(i, s)| {
            s.parse::<Mailbox>().map_err(|e| {
                ConfigError::new(
                    key(at, &format!("{name}[{i}]")),
                    format!("invalid address {s:?}: {e}"),
                )
            })
        })
        .collect()
}

impl Recipients {
    /// Parses the addresses (`at` is the key path, e.g. `structure[0].recipients`). An empty
    /// list falls back to the other one, so an alarm is never addressed to nobody; both empty
    /// is an error.
    pub fn validate(&self, at: &str) -> Result<RecipientLists, ConfigError> {
        let warning = parse_list(&self.warning, at, "warning")?;
        let alarm = parse_list(&self.alarm, at, "alarm")?;
        match (warning.is_empty(), alarm.is_empty()) {
            (true, true) => Err(ConfigError::new(
                key(at, "warning"),
                "no recipients: give at least one address in warning or alarm",
            )),
            (true, false) => Ok(RecipientLists {
                warning: alarm.clone(),
                alarm,
            }),
            (false, true) => Ok(RecipientLists {
                alarm: warning.clone(),
                warning,
            }),
            (false, false) => Ok(RecipientLists { warning, alarm }),
        }
    }
}

impl RecipientLists {
    /// The list for a mail whose highest level is `level` (`None`: only resolutions).
    pub fn for_level(&self, level: Option<Level>) -> &[Mailbox] {
        match level {
            Some(Level::Alarm) => &self.alarm,
            Some(Level::Warning) | None => &self.warning,
        }
    }

    /// The recipients of a mail reporting transitions at `levels` (a resolution counts at the
    /// level it had): the union of the lists of every level present, each address once, in
    /// list order (alarm list first). Nobody on the alarm list misses an alarm's news because
    /// the same mail also holds a warning, and the reverse.
    pub fn for_levels(&self, levels: impl IntoIterator<Item = Level>) -> Vec<Mailbox> {
        let mut alarm = false;
        let mut warning = false;
        for l in levels {
            match l {
                Level::Alarm => alarm = true,
                Level::Warning => warning = true,
            }
        }
        if !alarm && !warning {
            warning = true;
        }
        let mut out: Vec<Mailbox> = Vec::new();
        let lists = [(alarm, &self.alarm), (warning, &self.warning)];
        for m in lists
            .iter()
            .filter(|(on, _)| *on)
            .flat_map(|(_, l)| l.iter())
        {
            let addr: &str = m.email.as_ref();
            if !out.iter().any(|o| {
                let seen: &str = o.email.as_ref();
                seen.eq_ignore_ascii_case(addr)
            }) {
                out.push(m.clone());
            }
        }
        out
    }
}

/// One row of the per-field table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldSummary {
    /// Field id.
    pub field: String,
    /// Comparison status.
    pub status: FieldStatus,
    /// Change N versus the reference, metres.
    pub change_n_m: f64,
    /// Angle versus the reference, gon.
    pub angle_gon: f64,
    /// Offset along the reference normal, metres (signed).
    pub offset_m: f64,
    /// Sen slope of change N, metres per year (NaN: no trend yet).
    pub trend_m_per_year: f64,
    /// Mann–Kendall p of that trend (NaN: no trend yet).
    pub trend_p: f64,
}

impl FieldSummary {
    /// The row of a comparison and (optionally) its change-N trend.
    pub fn new(c: &FieldComparison, change_n_trend: Option<&TrendStats>) -> Self {
        let (slope, p) = match change_n_trend {
            Some(t) if t.status == TrendStatus::Ok => (t.sen_slope_per_year, t.mk_p),
            _ => (f64::NAN, f64::NAN),
        };
        Self {
            field: c.id.clone(),
            status: c.status,
            change_n_m: c.change_n_m,
            angle_gon: c.angle_gon,
            offset_m: c.offset_m,
            trend_m_per_year: slope,
            trend_p: p,
        }
    }
}

/// A picture for the mail: PNG bytes, or why there is none (shown as a note).
pub type Picture = Result<Vec<u8>, String>;

/// Everything one email is made of.
#[derive(Debug, Clone)]
pub struct MailInput<'a> {
    /// Structure name.
    pub structure: &'a str,
    /// Epoch id (for time-driven mails: the last epoch's).
    pub epoch_id: i64,
    /// Acquisition time of that epoch (shown in the subject).
    pub acquired_at: DateTime<Utc>,
    /// Number of earlier mails for this structure and epoch (0 for the first).
    pub sequence: u32,
    /// The transitions; only `notify = true` ones are reported.
    pub transitions: &'a [Transition],
    /// Alerts still firing that have no transition in this mail (listed as "still firing").
    pub still_firing: &'a [AlertState],
    /// Per-field numbers, looked up by field id for the table.
    pub fields: &'a [FieldSummary],
    /// Change-N colour raster over the grid.
    pub change_raster: Picture,
    /// Trend plot of the worst fields.
    pub trend_plot: Picture,
    /// Sender (`smtp.from`).
    pub from: &'a Mailbox,
    /// The structure's recipients.
    pub recipients: &'a RecipientLists,
    /// The Date header.
    pub date: DateTime<Utc>,
}

/// A composed mail, ready for [`super::smtp`].
#[derive(Debug, Clone)]
pub struct Composed {
    /// The message.
    pub message: Message,
    /// Its Message-ID, with the angle brackets.
    pub message_id: String,
    /// Its subject.
    pub subject: String,
    /// The highest level of the mail's new (not resolved) transitions, for the subject
    /// (`None`: resolutions only).
    pub level: Option<Level>,
    /// The recipients: every list of a level the mail reports ([`RecipientLists::for_levels`]).
    pub to: Vec<Mailbox>,
    /// The text part.
    pub text: String,
    /// The HTML part.
    pub html: String,
}

/// A time-driven email: transitions from [`super::rules::tick`] (overdue, reminders), about no
/// epoch.
#[derive(Debug, Clone)]
pub struct TimeMailInput<'a> {
    /// Structure name.
    pub structure: &'a str,
    /// Number of earlier time-driven mails for this structure (0 for the first).
    pub sequence: u32,
    /// The transitions; only `notify = true` ones are reported.
    pub transitions: &'a [Transition],
    /// Alerts still firing that have no transition in this mail.
    pub still_firing: &'a [AlertState],
    /// When the structure's last accepted epoch was processed (`None`: never), shown in the
    /// body.
    pub last_accepted_at: Option<DateTime<Utc>>,
    /// Sender (`smtp.from`).
    pub from: &'a Mailbox,
    /// The structure's recipients.
    pub recipients: &'a RecipientLists,
    /// The Date header (and the time shown in the subject).
    pub date: DateTime<Utc>,
}

/// What a mail is about: one epoch, or the passing of time.
#[derive(Debug, Clone, Copy)]
enum About {
    Epoch {
        id: i64,
        acquired_at: DateTime<Utc>,
    },
    Time {
        last_accepted_at: Option<DateTime<Utc>>,
        at: DateTime<Utc>,
    },
}

impl About {
    /// "epoch 42" / "time-driven", for error messages.
    fn label(self) -> String {
        match self {
            About::Epoch { id, .. } => format!("epoch {id}"),
            About::Time { .. } => "time-driven".to_string(),
        }
    }

    /// The opening sentence after the structure name.
    fn sentence(self) -> String {
        match self {
            About::Epoch { id, acquired_at } => format!(
                "epoch {id} acquired {} UTC",
                acquired_at.format("%Y-%m-%d %H:%M")
            ),
            About::Time {
                last_accepted_at, ..
            } => match last_accepted_at {
                Some(t) => format!(
                    "no new epoch; the last accepted one was processed {} UTC",
                    t.format("%Y-%m-%d %H:%M")
                ),
                None => "no accepted epoch yet".to_string(),
            },
        }
    }
}

/// Why a mail could not be composed.
#[derive(Debug, thiserror::Error)]
pub enum MailError {
    /// No transition to report.
    #[error("mail for {structure} {about}: no notified transition to report")]
    NothingToReport {
        /// Structure.
        structure: String,
        /// `epoch N` or `time-driven`.
        about: String,
    },
    /// lettre refused the message.
    #[error("mail for {structure} {about}: cannot build the message: {source}")]
    Build {
        /// Structure.
        structure: String,
        /// `epoch N` or `time-driven`.
        about: String,
        /// lettre's reason.
        source: lettre::error::Error,
    },
}

/// Escapes text for HTML element content and attribute values.
pub fn escape_html(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// Keeps `[A-Za-z0-9-]` and replaces anything else by `_` (for ids and boundaries).
pub(crate) fn token(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// The Message-ID of mail `sequence` about `epoch_id` of `structure`, sent from `from`.
pub fn message_id(structure: &str, epoch_id: i64, sequence: u32, from: &Mailbox) -> String {
    format!(
        "<damwatch.{}.{epoch_id}.{sequence}@{}>",
        token(structure),
        from.email.domain()
    )
}

/// The Message-ID of time-driven mail `sequence` of `structure` (`time` never clashes with an
/// epoch id, which is a number).
pub fn time_message_id(structure: &str, sequence: u32, from: &Mailbox) -> String {
    format!(
        "<damwatch.{}.time.{sequence}@{}>",
        token(structure),
        from.email.domain()
    )
}

const PNG_SIGNATURE: &[u8] = b"\x89PNG\r\n\x1a\n";

/// Checks the picture is PNG bytes; otherwise the reason it is left out.
fn usable_png(p: &Picture) -> Result<&[u8], String> {
    match p {
        Ok(b) if b.starts_with(PNG_SIGNATURE) => Ok(b),
        Ok(b) => Err(format!("not a PNG image ({} bytes)", b.len())),
        Err(e) => Err(e.clone()),
    }
}

/// How a transition reads in the "since the last email" column.
fn change_label(kind: TransitionKind) -> &'static str {
    match kind {
        TransitionKind::Firing => "new",
        TransitionKind::Escalated => "escalated",
        TransitionKind::Reminder => "still firing",
        TransitionKind::Resolved => "resolved",
        TransitionKind::Event => "event",
        TransitionKind::Pending => "pending",
        TransitionKind::Cancelled => "cancelled",
        TransitionKind::Acknowledged => "acknowledged",
        TransitionKind::Retired => "ended: rule removed",
    }
}

fn fmt_num(v: f64, scale: f64, decimals: usize, signed: bool) -> String {
    if !v.is_finite() {
        return "–".to_string();
    }
    if signed {
        format!("{:+.*}", decimals, v * scale)
    } else {
        format!("{:.*}", decimals, v * scale)
    }
}

fn plural(n: usize, one: &str, many: &str) -> String {
    if n == 1 {
        format!("1 {one}")
    } else {
        format!("{n} {many}")
    }
}

/// A table row: the field's numbers and what changed.
struct Row<'a> {
    field: &'a str,
    summary: Option<&'a FieldSummary>,
    changes: Vec<String>,
    level: Level,
}

impl Row<'_> {
    fn cells(&self) -> [String; 8] {
        let s = self.summary;
        let g = |f: fn(&FieldSummary) -> f64| s.map_or(f64::NAN, f);
        [
            self.field.to_string(),
            fmt_num(g(|s| s.change_n_m), 1000.0, 1, false),
            fmt_num(g(|s| s.angle_gon), 1.0, 4, false),
            fmt_num(g(|s| s.offset_m), 1000.0, 1, true),
            fmt_num(g(|s| s.trend_m_per_year), 1000.0, 2, true),
            fmt_num(g(|s| s.trend_p), 1.0, 3, false),
            s.map_or("–", |s| s.status.name()).to_string(),
            self.changes.join("; "),
        ]
    }
}

const HEADERS: [&str; 8] = [
    "field",
    "change N [mm]",
    "angle [gon]",
    "offset [mm]",
    "trend [mm/year]",
    "p",
    "status",
    "since the last email",
];

/// Composes the mail. Fails only when there is nothing to report or lettre refuses the
/// message; missing pictures become a note in both parts.
pub fn compose(input: &MailInput<'_>) -> Result<Composed, MailError> {
    compose_about(
        input,
        About::Epoch {
            id: input.epoch_id,
            acquired_at: input.acquired_at,
        },
        message_id(input.structure, input.epoch_id, input.sequence, input.from),
    )
}

/// Composes a time-driven mail (overdue, reminders between epochs): the same layout without
/// the per-field numbers and pictures. Fails as [`compose`] does.
pub fn compose_time_driven(input: &TimeMailInput<'_>) -> Result<Composed, MailError> {
    let why = "a time-driven email (no new epoch)".to_string();
    let full = MailInput {
        structure: input.structure,
        epoch_id: 0,
        acquired_at: input.date,
        sequence: input.sequence,
        transitions: input.transitions,
        still_firing: input.still_firing,
        fields: &[],
        change_raster: Err(why.clone()),
        trend_plot: Err(why),
        from: input.from,
        recipients: input.recipients,
        date: input.date,
    };
    compose_about(
        &full,
        About::Time {
            last_accepted_at: input.last_accepted_at,
            at: input.date,
        },
        time_message_id(input.structure, input.sequence, input.from),
    )
}

fn compose_about(
    input: &MailInput<'_>,
    about: About,
    message_id: String,
) -> Result<Composed, MailError> {
    let reported: Vec<&Transition> = input.transitions.iter().filter(|t| t.notify).collect();
    if reported.is_empty() {
        return Err(MailError::NothingToReport {
            structure: input.structure.to_string(),
            about: about.label(),
        });
    }
    // Resolutions and alerts ended by a configuration change are not alerts of their own.
    let level = reported
        .iter()
        .filter(|t| !matches!(t.kind, TransitionKind::Resolved | TransitionKind::Retired))
        .map(|t| t.level)
        .max();
    let to = input
        .recipients
        .for_levels(reported.iter().map(|t| t.level));
    let subject = subject(input.structure, about, level, &reported);

    // Field rows: one per field with a reported transition or a still-firing alert.
    let mut rows: Vec<Row<'_>> = Vec::new();
    let mut system: Vec<&Transition> = Vec::new();
    for t in &reported {
        let Some(field) = t.field.as_deref() else {
            system.push(t);
            continue;
        };
        let change = format!("{} {} ({})", change_label(t.kind), t.level, t.alert);
        match rows.iter_mut().find(|r| r.field == field) {
            Some(r) => {
                r.changes.push(change);
                r.level = r.level.max(t.level);
            }
            None => rows.push(Row {
                field,
                summary: input.fields.iter().find(|s| s.field == field),
                changes: vec![change],
                level: t.level,
            }),
        }
    }
    for s in input.still_firing {
        let Some(field) = s.field.as_deref() else {
            continue;
        };
        if reported
            .iter()
            .any(|t| t.field == s.field && t.alert == s.alert)
        {
            continue;
        }
        let change = format!("still firing {} ({})", s.level, s.alert);
        match rows.iter_mut().find(|r| r.field == field) {
            Some(r) => r.changes.push(change),
            None => rows.push(Row {
                field,
                summary: input.fields.iter().find(|x| x.field == field),
                changes: vec![change],
                level: s.level,
            }),
        }
    }
    rows.sort_by(|a, b| b.level.cmp(&a.level).then_with(|| a.field.cmp(b.field)));

    let raster = usable_png(&input.change_raster);
    let trend = usable_png(&input.trend_plot);
    let cid_base = message_id.trim_matches(|c| c == '<' || c == '>');
    let raster_cid = format!("change-n.{cid_base}");
    let trend_cid = format!("trend.{cid_base}");

    let text = text_part(
        input, about, &subject, &rows, &system, &reported, &raster, &trend,
    );
    let html = html_part(
        input,
        about,
        &subject,
        &rows,
        &system,
        &reported,
        &raster,
        &trend,
        &raster_cid,
        &trend_cid,
    );

    let boundary = |n: &str| format!("damwatch-{n}-{}", token(cid_base));
    let html_single = SinglePart::html(html.clone());
    let html_part = if raster.is_err() && trend.is_err() {
        MultiPart::builder()
            .kind(MultiPartKind::Alternative)
            .boundary(boundary("alt"))
            .singlepart(SinglePart::plain(text.clone()))
            .singlepart(html_single)
    } else {
        let mut related = MultiPart::builder()
            .kind(MultiPartKind::Related)
            .boundary(boundary("rel"))
            .singlepart(html_single);
        if let Ok(png) = raster {
            related = related.singlepart(
                Attachment::new_inline_with_name(raster_cid.clone(), "change-n.png".to_string())
                    .body(png.to_vec(), png_type()),
            );
        }
        if let Ok(png) = trend {
            related = related.singlepart(
                Attachment::new_inline_with_name(trend_cid.clone(), "trend.png".to_string())
                    .body(png.to_vec(), png_type()),
            );
        }
        MultiPart::builder()
            .kind(MultiPartKind::Alternative)
            .boundary(boundary("alt"))
            .singlepart(SinglePart::plain(text.clone()))
            .multipart(related)
    };

    let message = message_builder(input.from, &subject, &message_id, input.date, &to)
        .multipart(html_part)
        .map_err(|source| MailError::Build {
            structure: input.structure.to_string(),
            about: about.label(),
            source,
        })?;
    Ok(Composed {
        message,
        message_id,
        subject,
        level,
        to,
        text,
        html,
    })
}

/// The headers every damwatch email has: sender, subject, Message-ID, date, user agent and the
/// recipients.
pub(crate) fn message_builder(
    from: &Mailbox,
    subject: &str,
    message_id: &str,
    date: DateTime<Utc>,
    to: &[Mailbox],
) -> lettre::message::MessageBuilder {
    let mut builder = Message::builder()
        .from(from.clone())
        .subject(subject)
        .message_id(Some(message_id.to_string()))
        .date(SystemTime::from(date))
        .user_agent(format!("damwatch {}", env!("CARGO_PKG_VERSION")));
    for m in to {
        builder = builder.to(m.clone());
    }
    builder
}

fn png_type() -> ContentType {
    // "image/png" is a valid MIME type literal; parse cannot fail on it, but stay total.
    ContentType::parse("image/png").unwrap_or(ContentType::TEXT_PLAIN)
}

fn subject(
    structure: &str,
    about: About,
    level: Option<Level>,
    reported: &[&Transition],
) -> String {
    let only_retired = reported.iter().all(|t| t.kind == TransitionKind::Retired);
    let prefix = match level {
        Some(Level::Alarm) => "[ALARM]",
        Some(Level::Warning) => "[WARNING]",
        // Not an all-clear: nothing was measured.
        None if only_retired => "[CONFIGURATION]",
        None => "[RESOLVED]",
    };
    let fields_with = |kinds: &[TransitionKind]| {
        let mut f: Vec<&str> = reported
            .iter()
            .filter(|t| kinds.contains(&t.kind) && t.metric.is_some())
            .filter_map(|t| t.field.as_deref())
            .collect();
        f.sort_unstable();
        f.dedup();
        f
    };
    let firing = fields_with(&[TransitionKind::Firing]);
    let escalated = fields_with(&[TransitionKind::Escalated]);
    let reminded = fields_with(&[TransitionKind::Reminder]);
    let mut resolved: Vec<(Option<&str>, &str)> = reported
        .iter()
        .filter(|t| t.kind == TransitionKind::Resolved)
        .map(|t| (t.field.as_deref(), t.alert.as_str()))
        .collect();
    resolved.dedup();
    let firing_only: Vec<&&str> = firing.iter().filter(|f| !escalated.contains(f)).collect();
    let mut parts = Vec::new();
    if !firing_only.is_empty() {
        parts.push(format!(
            "{} firing",
            plural(firing_only.len(), "field", "fields")
        ));
    }
    if !escalated.is_empty() {
        parts.push(format!(
            "{} escalated",
            plural(escalated.len(), "field", "fields")
        ));
    }
    if !reminded.is_empty() {
        parts.push(format!("{} still firing", reminded.len()));
    }
    let sys = |alert: &str| {
        reported
            .iter()
            .filter(|t| {
                t.alert == alert
                    && !matches!(t.kind, TransitionKind::Resolved | TransitionKind::Retired)
            })
            .count()
    };
    use super::rules::{
        SYSTEM_BACKUP_STALE, SYSTEM_CONTROL_MOVED, SYSTEM_DISK_LOW, SYSTEM_DROP_UNREADABLE,
        SYSTEM_EPOCH_FAILED, SYSTEM_FIELD_UNUSABLE, SYSTEM_IMPLAUSIBLE_CHANGE, SYSTEM_OVERDUE,
        SYSTEM_TMP_LOW,
    };
    let implausible = sys(SYSTEM_IMPLAUSIBLE_CHANGE);
    if implausible > 0 {
        parts.push(format!(
            "{} with an implausible change",
            plural(implausible, "field", "fields")
        ));
    }
    // Unusable fields configured as an alarm (`unusable_field = "alarm"`) come first with
    // the other alarms; as a warning, after the rest.
    let unusable = sys(SYSTEM_FIELD_UNUSABLE);
    let unusable_alarm = reported
        .iter()
        .any(|t| t.alert == SYSTEM_FIELD_UNUSABLE && t.level == super::rules::Level::Alarm);
    let unusable_part = format!("{} unusable", plural(unusable, "field", "fields"));
    if unusable > 0 && unusable_alarm {
        parts.push(unusable_part.clone());
    }
    if sys(SYSTEM_EPOCH_FAILED) > 0 {
        parts.push("epoch failed".to_string());
    }
    if sys(SYSTEM_OVERDUE) > 0 {
        parts.push("overdue".to_string());
    }
    if sys(SYSTEM_DISK_LOW) > 0 {
        parts.push("disk low".to_string());
    }
    if sys(SYSTEM_TMP_LOW) > 0 {
        parts.push("temporary space low".to_string());
    }
    if sys(SYSTEM_BACKUP_STALE) > 0 {
        parts.push("backup overdue".to_string());
    }
    if sys(SYSTEM_DROP_UNREADABLE) > 0 {
        parts.push("drop folder unreadable".to_string());
    }
    if sys(SYSTEM_CONTROL_MOVED) > 0 {
        parts.push("control fields moved".to_string());
    }
    if unusable > 0 && !unusable_alarm {
        parts.push(unusable_part);
    }
    if !resolved.is_empty() {
        parts.push(format!("{} resolved", resolved.len()));
    }
    let retired = reported
        .iter()
        .filter(|t| t.kind == TransitionKind::Retired)
        .count();
    if retired > 0 {
        parts.push(format!(
            "{} ended by a configuration change",
            plural(retired, "alert", "alerts")
        ));
    }
    let when = match about {
        About::Epoch { acquired_at, .. } => {
            format!("epoch {}", acquired_at.format("%Y-%m-%d %H:%M"))
        }
        About::Time { at, .. } => format!("at {} UTC", at.format("%Y-%m-%d %H:%M")),
    };
    format!("{prefix} {structure}: {} ({when})", parts.join(", "))
}

#[allow(clippy::too_many_arguments)]
fn text_part(
    input: &MailInput<'_>,
    about: About,
    subject: &str,
    rows: &[Row<'_>],
    system: &[&Transition],
    reported: &[&Transition],
    raster: &Result<&[u8], String>,
    trend: &Result<&[u8], String>,
) -> String {
    let mut t = String::new();
    let _ = writeln!(t, "{subject}\n");
    let _ = writeln!(t, "Structure {}, {}.\n", input.structure, about.sentence());
    if !system.is_empty() {
        let _ = writeln!(t, "System:");
        for s in system {
            let _ = writeln!(t, "  - {}: {}", change_label(s.kind), s.message);
        }
        let _ = writeln!(t);
    }
    if !rows.is_empty() {
        let cells: Vec<[String; 8]> = rows.iter().map(Row::cells).collect();
        let mut widths = HEADERS.map(|h| h.chars().count());
        for c in &cells {
            for (w, s) in widths.iter_mut().zip(c) {
                *w = (*w).max(s.chars().count());
            }
        }
        let line = |c: &[String]| {
            let mut l = String::new();
            for (i, (s, w)) in c.iter().zip(widths).enumerate() {
                // Numbers right-aligned, text left-aligned; the last column unpadded.
                if i == 7 {
                    l.push_str(s);
                } else if (1..=5).contains(&i) {
                    let _ = write!(l, "{s:>w$}  ");
                } else {
                    let _ = write!(l, "{s:<w$}  ");
                }
            }
            l.trim_end().to_string()
        };
        let _ = writeln!(t, "{}", line(&HEADERS.map(str::to_string)));
        for c in &cells {
            let _ = writeln!(t, "{}", line(c));
        }
        let _ = writeln!(t);
    }
    let details: Vec<&&Transition> = reported.iter().filter(|t| t.field.is_some()).collect();
    if !details.is_empty() {
        let _ = writeln!(t, "Details:");
        for d in details {
            let silenced = d
                .silenced_by
                .as_ref()
                .map_or_else(String::new, |s| format!(" [silenced: {s}]"));
            let _ = writeln!(
                t,
                "  - {} {} {}: {}{silenced}",
                change_label(d.kind),
                d.level,
                d.alert,
                d.message
            );
        }
        let _ = writeln!(t);
    }
    for (name, p) in [("change-N raster", raster), ("trend plot", trend)] {
        match p {
            Ok(_) => {
                let _ = writeln!(t, "The {name} is in the HTML part.");
            }
            Err(e) => {
                let _ = writeln!(t, "The {name} is not available: {e}");
            }
        }
    }
    let _ = writeln!(
        t,
        "\n-- \ndamwatch {}: acknowledge with `damwatch alerts ack`.",
        env!("CARGO_PKG_VERSION")
    );
    t
}

#[allow(clippy::too_many_arguments)]
fn html_part(
    input: &MailInput<'_>,
    about: About,
    subject: &str,
    rows: &[Row<'_>],
    system: &[&Transition],
    reported: &[&Transition],
    raster: &Result<&[u8], String>,
    trend: &Result<&[u8], String>,
    raster_cid: &str,
    trend_cid: &str,
) -> String {
    let e = escape_html;
    let mut h = String::new();
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>{}</title></head>\n<body style=\"font-family:sans-serif\">\n<h2>{}</h2>\n<p>Structure <b>{}</b>, {}.</p>\n",
        e(subject),
        e(subject),
        e(input.structure),
        e(&about.sentence())
    );
    if !system.is_empty() {
        h.push_str("<h3>System</h3>\n<ul>\n");
        for s in system {
            let _ = writeln!(h, "<li>{}: {}</li>", e(change_label(s.kind)), e(&s.message));
        }
        h.push_str("</ul>\n");
    }
    if !rows.is_empty() {
        h.push_str("<table border=\"1\" cellspacing=\"0\" cellpadding=\"4\">\n<tr>");
        for hd in HEADERS {
            let _ = write!(h, "<th>{}</th>", e(hd));
        }
        h.push_str("</tr>\n");
        for r in rows {
            let colour = match r.level {
                Level::Alarm => "#f8d0d0",
                Level::Warning => "#fff0c0",
            };
            let _ = write!(h, "<tr style=\"background:{colour}\">");
            for (i, c) in r.cells().iter().enumerate() {
                let align = if (1..=5).contains(&i) {
                    " align=\"right\""
                } else {
                    ""
                };
                let _ = write!(h, "<td{align}>{}</td>", e(c));
            }
            h.push_str("</tr>\n");
        }
        h.push_str("</table>\n");
    }
    let details: Vec<&&Transition> = reported.iter().filter(|t| t.field.is_some()).collect();
    if !details.is_empty() {
        h.push_str("<h3>Details</h3>\n<ul>\n");
        for d in details {
            let _ = writeln!(
                h,
                "<li>{} {} {}: {}</li>",
                e(change_label(d.kind)),
                e(d.level.name()),
                e(&d.alert),
                e(&d.message)
            );
        }
        h.push_str("</ul>\n");
    }
    for (name, p, cid) in [
        ("Change N over the grid", raster, raster_cid),
        ("Trend of the worst fields", trend, trend_cid),
    ] {
        let _ = writeln!(h, "<h3>{}</h3>", e(name));
        match p {
            Ok(_) => {
                let _ = writeln!(h, "<p><img src=\"cid:{}\" alt=\"{}\"></p>", e(cid), e(name));
            }
            Err(why) => {
                let _ = writeln!(h, "<p><i>Not available: {}</i></p>", e(why));
            }
        }
    }
    let _ = writeln!(
        h,
        "<p style=\"color:#666\">damwatch {}</p>\n</body></html>",
        e(env!("CARGO_PKG_VERSION"))
    );
    h
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use crate::alert::rules::{Phase, RuleMetric};

    fn transition(
        field: Option<&str>,
        alert: &str,
        level: Level,
        kind: TransitionKind,
    ) -> Transition {
        Transition {
            structure: "s".into(),
            field: field.map(str::to_string),
            alert: alert.into(),
            metric: field.map(|_| RuleMetric::Reference(crate::alert::rules::Metric::ChangeN)),
            level,
            kind,
            from: Phase::Inactive,
            to: Phase::Firing,
            value: Some(0.04),
            above: Some(0.03),
            clear_below: Some(0.025),
            epoch_id: Some(7),
            at: DateTime::<Utc>::from_timestamp(1_800_000_000, 0).unwrap(),
            notify: true,
            silenced_by: None,
            message: "change_n <b>&</b>".into(),
        }
    }

    fn lists() -> RecipientLists {
        Recipients {
            warning: vec!["w@example.org".into()],
            alarm: vec!["a@example.org".into(), "b@example.org".into()],
        }
        .validate("r")
        .unwrap()
    }

    #[test]
    fn escapes_every_special_character() {
        assert_eq!(
            escape_html(r#"<a href="x">&'</a>"#),
            "&lt;a href=&quot;x&quot;&gt;&amp;&#39;&lt;/a&gt;"
        );
    }

    #[test]
    fn recipients_validate_and_fall_back() {
        let e = Recipients {
            warning: vec!["ok@example.org".into(), "not an address".into()],
            alarm: vec![],
        }
        .validate("structure[1].recipients")
        .unwrap_err();
        assert_eq!(e.key, "structure[1].recipients.warning[1]");
        let only_warning = Recipients {
            warning: vec!["w@example.org".into()],
            alarm: vec![],
        }
        .validate("r")
        .unwrap();
        assert_eq!(only_warning.alarm, only_warning.warning);
        assert!(Recipients::default().validate("r").is_err());
    }

    #[test]
    fn subject_counts_and_level_pick_recipients() {
        let l = lists();
        let from: Mailbox = "damwatch <dw@dam.example.org>".parse().unwrap();
        let ts = [
            transition(
                Some("001_002"),
                "alarm:change_n",
                Level::Alarm,
                TransitionKind::Firing,
            ),
            transition(
                Some("001_003"),
                "warning:change_n",
                Level::Warning,
                TransitionKind::Firing,
            ),
            transition(
                Some("000_001"),
                "warning:change_n",
                Level::Warning,
                TransitionKind::Resolved,
            ),
            Transition {
                notify: false,
                ..transition(
                    Some("009_009"),
                    "warning:angle",
                    Level::Alarm,
                    TransitionKind::Firing,
                )
            },
        ];
        let at = DateTime::parse_from_rfc3339("2026-12-12T08:00:00Z")
            .unwrap()
            .to_utc();
        let input = MailInput {
            structure: "klimkowka-downstream",
            epoch_id: 42,
            acquired_at: at,
            sequence: 0,
            transitions: &ts,
            still_firing: &[],
            fields: &[],
            change_raster: Err("the raster is not implemented yet".into()),
            trend_plot: Ok(b"GIF89a".to_vec()),
            from: &from,
            recipients: &l,
            date: at,
        };
        let c = compose(&input).unwrap();
        assert_eq!(
            c.subject,
            "[ALARM] klimkowka-downstream: 2 fields firing, 1 resolved (epoch 2026-12-12 08:00)"
        );
        // An alarm and warnings in one mail: both lists, each address once.
        let mut both = l.alarm.clone();
        both.extend(l.warning.clone());
        assert_eq!(c.to, both);
        assert_eq!(
            c.message_id,
            "<damwatch.klimkowka-downstream.42.0@dam.example.org>"
        );
        // The unnotified transition is not listed; the HTML is escaped.
        assert!(!c.text.contains("009_009"));
        assert!(c.html.contains("change_n &lt;b&gt;&amp;&lt;/b&gt;"));
        assert!(!c.html.contains("<b>&</b>"));
        assert!(
            c.text
                .contains("not available: the raster is not implemented yet")
        );
        assert!(c.text.contains("not available: not a PNG image (6 bytes)"));
        // Same input, same bytes (stable boundaries, date and id).
        assert_eq!(
            compose(&input).unwrap().message.formatted(),
            c.message.formatted()
        );

        let resolved_only = [ts[2].clone()];
        let c = compose(&MailInput {
            transitions: &resolved_only,
            ..input.clone()
        })
        .unwrap();
        assert!(
            c.subject
                .starts_with("[RESOLVED] klimkowka-downstream: 1 resolved")
        );
        assert_eq!(c.to, l.warning);

        // An alarm's resolution goes to the alarm list (the level it had).
        let alarm_resolved = [transition(
            Some("001_002"),
            "alarm:change_n",
            Level::Alarm,
            TransitionKind::Resolved,
        )];
        let c = compose(&MailInput {
            transitions: &alarm_resolved,
            ..input.clone()
        })
        .unwrap();
        assert_eq!(c.to, l.alarm);

        // A time-driven mail (overdue): its own Message-ID series, no field table, the time
        // in the subject instead of an epoch.
        let overdue = [Transition {
            epoch_id: None,
            ..transition(
                None,
                crate::alert::rules::SYSTEM_OVERDUE,
                Level::Warning,
                TransitionKind::Firing,
            )
        }];
        let t = compose_time_driven(&TimeMailInput {
            structure: "klimkowka-downstream",
            sequence: 3,
            transitions: &overdue,
            still_firing: &[],
            last_accepted_at: Some(at - chrono::TimeDelta::days(20)),
            from: &from,
            recipients: &l,
            date: at,
        })
        .unwrap();
        assert_eq!(
            t.subject,
            "[WARNING] klimkowka-downstream: overdue (at 2026-12-12 08:00 UTC)"
        );
        assert_eq!(
            t.message_id,
            "<damwatch.klimkowka-downstream.time.3@dam.example.org>"
        );
        assert_eq!(t.to, l.warning);
        assert!(
            t.text
                .contains("no new epoch; the last accepted one was processed 2026-11-22 08:00"),
            "{}",
            t.text
        );
        assert!(
            !t.text.contains("change N [mm]"),
            "no field table: {}",
            t.text
        );

        let none: [Transition; 0] = [];
        assert!(matches!(
            compose(&MailInput {
                transitions: &none,
                ..input
            }),
            Err(MailError::NothingToReport { .. })
        ));
    }
}
