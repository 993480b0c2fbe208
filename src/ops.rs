//! The operators' commands: `alerts list|ack|silence|unsilence`, `status` and `test-email`.
//!
//! In: the configuration file, the store it names (alert states, transitions, silences, epochs,
//! outbox) and the command's options. Out: text or JSON on stdout, and for `ack`, `silence` and
//! `unsilence` rows written in one transaction each. Nothing here evaluates rules: an
//! acknowledgement goes through [`crate::alert::rules::acknowledge`], and the daemon picks up
//! acknowledgements and silences from the database at its next evaluation.

use std::io::Write;
use std::path::Path;

use anyhow::Context as _;

use crate::store::alerts::OutboxScope;
use chrono::{DateTime, TimeDelta, Utc};
use lettre::message::Mailbox;
use serde_json::{Value, json};

use crate::alert::rules::{Ack, AlertState, Phase, RuleMetric, fmt_value};
use crate::alert::smtp::{self, FailureClass, Mailer, SendError, SetupError, Smtp, Stage};
use crate::config::Config;
use crate::store::alert_states::{self, StoredState};
use crate::store::report::{block_on, open_configured};
use crate::store::silences::{self, NewSilence, SilenceRow, SilenceStatus};
use crate::store::{self, FailAt, Store, StoreError, epochs, parse_ts, structures};

/// Output format of the operator commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OpsFormat {
    /// Aligned columns for people.
    Table,
    /// One JSON document for tools.
    Json,
}

/// `damwatch alerts` options.
#[derive(Debug, Clone, clap::Args)]
pub struct AlertsArgs {
    /// What to do.
    #[command(subcommand)]
    pub command: AlertsCommand,
}

/// `damwatch alerts` subcommands.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum AlertsCommand {
    /// Show the alerts (pending and firing unless --all) and the silences in force.
    #[command(
        after_help = "Examples:\n  damwatch alerts list\n  damwatch alerts list --structure klimkowka-downstream --all\n  damwatch alerts list --format json"
    )]
    List(ListArgs),
    /// Acknowledge a firing or pending alert: its reminders stop until it resolves.
    #[command(
        after_help = "Examples:\n  damwatch alerts ack 12 --by \"J. Nowak\"\n  damwatch alerts ack 12 --by \"J. Nowak\" --note \"checked on site, crack at joint 14 reported\""
    )]
    Ack(AckArgs),
    /// Mute the emails of a structure (or of one field or metric) for a while; alerts are still
    /// evaluated and recorded.
    #[command(
        after_help = "Examples:\n  damwatch alerts silence --structure klimkowka-downstream --for 2d --by \"J. Nowak\" --reason \"scanner service\"\n  damwatch alerts silence --structure klimkowka-downstream --field 002_005 --metric change_n \\\n      --until 2026-12-20T16:00:00Z --by \"J. Nowak\" --reason \"scaffolding on blocks 14-15\""
    )]
    Silence(SilenceArgs),
    /// End a silence before its time.
    #[command(after_help = "Examples:\n  damwatch alerts unsilence 3 --by \"J. Nowak\"")]
    Unsilence(UnsilenceArgs),
}

/// `damwatch alerts list` options.
#[derive(Debug, Clone, clap::Args)]
pub struct ListArgs {
    /// Only this structure.
    #[arg(long)]
    pub structure: Option<String>,
    /// Every alert state (also inactive and resolved) and every silence (also ended ones).
    #[arg(long)]
    pub all: bool,
    /// Output format.
    #[arg(long, value_enum, default_value = "table")]
    pub format: OpsFormat,
}

/// `damwatch alerts ack` options.
#[derive(Debug, Clone, clap::Args)]
pub struct AckArgs {
    /// The alert's id, as `alerts list` shows it.
    pub id: i64,
    /// Who acknowledges (recorded).
    #[arg(long)]
    pub by: String,
    /// What was checked or done (recorded).
    #[arg(long, default_value = "")]
    pub note: String,
}

/// `damwatch alerts silence` options.
#[derive(Debug, Clone, clap::Args)]
#[command(group(clap::ArgGroup::new("span").required(true).args(["for_", "until"])))]
pub struct SilenceArgs {
    /// The configured structure.
    #[arg(long)]
    pub structure: String,
    /// Only this field (default: every field, and the structure's system alerts).
    #[arg(long)]
    pub field: Option<String>,
    /// Only this rule metric as written in the rules: change_n, angle, offset, tilt_u, tilt_v,
    /// `step:METRIC` or `trend:METRIC` (default: every metric, and system alerts).
    #[arg(long)]
    pub metric: Option<RuleMetric>,
    /// How long, from now: e.g. 2d, 36h, 1w.
    #[arg(long = "for", value_name = "DURATION")]
    pub for_: Option<String>,
    /// Until when, RFC 3339 (e.g. 2026-12-20T16:00:00Z).
    #[arg(long, value_name = "TIME")]
    pub until: Option<String>,
    /// Who sets it (recorded).
    #[arg(long)]
    pub by: String,
    /// Why (recorded, and named on every transition it mutes).
    #[arg(long)]
    pub reason: String,
}

/// `damwatch alerts unsilence` options.
#[derive(Debug, Clone, clap::Args)]
pub struct UnsilenceArgs {
    /// The silence's id, as `alerts list` shows it.
    pub id: i64,
    /// Who ends it (recorded).
    #[arg(long)]
    pub by: String,
}

/// `damwatch status` options.
#[derive(Debug, Clone, clap::Args)]
pub struct StatusArgs {
    /// Output format.
    #[arg(long, value_enum, default_value = "table")]
    pub format: OpsFormat,
    /// One line for a monitoring system (Nagios, Icinga, Zabbix, Checkmk), and the exit status
    /// by the monitoring-plugin convention: 0 OK, 1 WARNING, 2 CRITICAL, 3 UNKNOWN.
    #[arg(long, conflicts_with = "format")]
    pub check: bool,
}

/// `damwatch test-email` options.
#[derive(Debug, Clone, clap::Args)]
pub struct TestEmailArgs {
    /// Recipient; repeat for several (default: every address in the structures' recipients).
    #[arg(long, value_name = "ADDR")]
    pub to: Vec<String>,
}

/// Runs `damwatch alerts ...`.
pub fn run_alerts(config: &Path, args: &AlertsArgs) -> anyhow::Result<()> {
    block_on(async {
        let (cfg, store) =
            open_configured(config, matches!(args.command, AlertsCommand::Silence(_))).await?;
        let stdout = std::io::stdout();
        let mut out = stdout.lock();
        let now = Utc::now();
        let r = match &args.command {
            AlertsCommand::List(a) => list(&cfg, &store, a, now, &mut out).await,
            AlertsCommand::Ack(a) => ack(&store, a, now, &mut out).await,
            AlertsCommand::Silence(a) => silence(&cfg, &store, a, now, &mut out).await,
            AlertsCommand::Unsilence(a) => unsilence(&store, a, now, &mut out).await,
        };
        store.close().await;
        r
    })?
}

/// How long an email may wait in the outbox before `status --check` calls the mail path
/// broken: the notifier retries with growing waits, and a relay that is down for an hour has
/// kept every alarm of that hour from the operators.
pub const CHECK_EMAIL_LATE: TimeDelta = TimeDelta::hours(1);

/// `status --check`: the monitoring-plugin exit status (0 OK, 1 WARNING, 2 CRITICAL) and the
/// text, one summary line (`DAMWATCH CRITICAL - ...` with performance data after `|`) and one
/// line per problem. CRITICAL: the daemon not running (stopped, never started, not seen for two
/// check intervals), an alarm-level alert firing, an email given up on or waiting longer than
/// [`CHECK_EMAIL_LATE`], a structure whose configured reference is not taken (none of its
/// scans is processed). WARNING: a warning-level alert firing, a structure overdue, its last
/// epoch failed, a configured recipient the mail server refuses, the last backup older than
/// 1.5 × `[store] backup_every`.
pub async fn check(
    cfg: &Config,
    store: &Store,
    now: DateTime<Utc>,
    mut problems: Vec<(u8, String)>,
) -> anyhow::Result<(u8, String)> {
    let run = crate::store::runs::latest(&mut *store.conn().await?, 1)
        .await
        .context("reading the daemon's runs")?
        .pop();
    match &run {
        None => problems.push((2, "daemon never started on this database".into())),
        Some(r) => match daemon_state(cfg, r, now)? {
            ("running", _) => {}
            ("stopped", _) => problems.push((
                2,
                format!(
                    "daemon stopped (cleanly at {})",
                    fmt_stored(r.stopped_at.as_deref().unwrap_or(""))
                ),
            )),
            (_, age) => problems.push((
                2,
                format!(
                    "daemon not seen for {} (died or hangs)",
                    fmt_age(TimeDelta::seconds(age))
                ),
            )),
        },
    }
    let (mut alarms, mut warnings, mut pending, mut failed, mut overdue) = (0, 0, 0, 0, 0);
    for st in &cfg.structures {
        let s = structure_status(store, st, now).await?;
        let name = &s.structure;
        alarms += s.firing_alarm;
        warnings += s.firing - s.firing_alarm;
        pending += s.outbox_pending;
        failed += s.outbox_failed;
        if s.firing_alarm > 0 {
            problems.push((
                2,
                format!(
                    "{name}: {} alarm{} firing",
                    s.firing_alarm,
                    plural(s.firing_alarm)
                ),
            ));
        }
        if s.firing > s.firing_alarm {
            let n = s.firing - s.firing_alarm;
            problems.push((1, format!("{name}: {n} warning{} firing", plural(n))));
        }
        if s.outbox_failed > 0 {
            problems.push((
                2,
                format!(
                    "{name}: {} email{} given up on (the mail server refused them)",
                    s.outbox_failed,
                    plural(usize::try_from(s.outbox_failed).unwrap_or(2))
                ),
            ));
        }
        if let Some(age) = s.oldest_pending_email_age_s
            && age > CHECK_EMAIL_LATE.num_seconds()
        {
            problems.push((
                2,
                format!(
                    "{name}: an email waits for {} (the mail path is broken)",
                    fmt_age(TimeDelta::seconds(age))
                ),
            ));
        }
        if let Some(by) = s.overdue_by_s {
            overdue += 1;
            problems.push((
                1,
                format!(
                    "{name}: scan overdue by {}",
                    fmt_age(TimeDelta::seconds(by))
                ),
            ));
        }
        if let (Some(e), Some(err)) = (&s.last_epoch, &s.last_epoch_error)
            && e["id"] == err["epoch_id"]
        {
            problems.push((1, format!("{name}: the last epoch failed")));
        }
        if let Some(p) = &s.reference_problem {
            problems.push((
                2,
                format!("{name}: not monitored: the configured reference is not taken: {p}"),
            ));
        }
        for r in &s.recipients_refused {
            problems.push((
                1,
                format!(
                    "{name}: recipient {} refused by the mail server ({} email{} in a row)",
                    r.reply,
                    r.emails,
                    plural(r.emails)
                ),
            ));
        }
    }
    // Emails about no one structure (damwatch runs again).
    let other =
        crate::store::alerts::outbox_backlog(&mut *store.conn().await?, OutboxScope::NoStructure)
            .await?;
    pending += other.pending;
    failed += other.failed;
    if other.failed > 0 {
        problems.push((2, format!("{} system email(s) given up on", other.failed)));
    }
    if let Some(o) = &other.oldest_pending {
        let age = now - parse_ts(o)?;
        if age > CHECK_EMAIL_LATE {
            problems.push((
                2,
                format!(
                    "a system email waits for {} (the mail path is broken)",
                    fmt_age(age)
                ),
            ));
        }
    }
    // The last email sent: through the fallback relay means the first relay is broken, and
    // without a repair the next failure of the fallback stops every email.
    if let Some(last) = crate::store::alerts::last_sent(&mut *store.conn().await?).await?
        && let Some(why) = &last.first_relay_error
    {
        problems.push((
            1,
            format!(
                "the last email (sent {}) went through the fallback relay: the first relay \
                 failed: {why}",
                fmt_stored(&last.sent_at)
            ),
        ));
    }
    if let Some(every) = cfg
        .store
        .backup_every
        .and_then(|d| TimeDelta::from_std(d).ok())
    {
        let last = crate::store::backup::last(&mut *store.conn().await?)
            .await
            .context("reading the last backup")?;
        let age = match &last {
            Some(b) => Some(now - parse_ts(&b.finished_at)?),
            None => None,
        };
        if age.is_none_or(|a| a > every * 3 / 2) {
            problems.push((
                1,
                match age {
                    Some(a) => format!("last database backup {} ago", fmt_age(a)),
                    None => "no database backup recorded".into(),
                },
            ));
        }
    }
    problems.sort_by_key(|p| std::cmp::Reverse(p.0));
    let code = problems.first().map_or(0, |p| p.0);
    let word = ["OK", "WARNING", "CRITICAL"][usize::from(code)];
    let summary = if problems.is_empty() {
        format!(
            "daemon running, {} structure{}, no alert firing",
            cfg.structures.len(),
            plural(cfg.structures.len())
        )
    } else {
        problems
            .iter()
            .map(|p| p.1.as_str())
            .collect::<Vec<_>>()
            .join("; ")
    };
    let mut text = format!(
        "DAMWATCH {word} - {summary} | alarms_firing={alarms} warnings_firing={warnings} \
         emails_pending={pending} emails_failed={failed} structures_overdue={overdue}\n"
    );
    for p in &problems {
        text.push_str(&format!(
            "{}: {}\n",
            ["OK", "WARNING", "CRITICAL"][usize::from(p.0)],
            p.1
        ));
    }
    Ok((code, text))
}

fn plural(n: usize) -> &'static str {
    if n == 1 { "" } else { "s" }
}

/// Runs `damwatch status --check`; returns the process's exit status (3, UNKNOWN, when neither
/// the configuration nor the one the daemon last started with can be used, or the database
/// cannot be read).
///
/// `not_found`: what to say when neither the configuration nor the last good one can be used
/// and the configuration does not exist (which path was looked for, and how to give one).
pub fn run_status_check(config: &Path, not_found: Option<String>) -> u8 {
    let r = block_on(async {
        // A configuration that cannot be used is checked with the one the daemon last started
        // with (crate::last_good): the daemon may still run with it, and a restart would fail.
        let (cfg, problem) = crate::last_good::config_or_last_good(config)
            .map_err(|e| anyhow::Error::msg(not_found.unwrap_or(e)))?;
        let problems = problem
            .map(|(e, lg)| {
                let e = e
                    .to_string()
                    .split_whitespace()
                    .collect::<Vec<_>>()
                    .join(" ");
                (
                    1,
                    format!(
                        "the configuration cannot be used: {e}; the daemon would not start \
                         with it (checked with the one it last started with, saved {})",
                        crate::store::readable_ts(&lg.saved_at)
                    ),
                )
            })
            .into_iter()
            .collect();
        let store = crate::store::report::open_store(&cfg, false).await?;
        let r = check(&cfg, &store, Utc::now(), problems).await;
        store.close().await;
        r
    });
    match r.and_then(|r| r) {
        Ok((code, text)) => {
            // The exit status is the answer; text its reader cannot take changes nothing.
            let _ = crate::print_out(&text);
            code
        }
        Err(e) => {
            let _ = crate::print_out(&format!(
                "DAMWATCH UNKNOWN - {}\n",
                format!("{e:#}").replace('\n', " ")
            ));
            3
        }
    }
}

/// Runs `damwatch status`.
pub fn run_status(config: &Path, args: &StatusArgs) -> anyhow::Result<()> {
    block_on(async {
        let (cfg, store) = open_configured(config, false).await?;
        let stdout = std::io::stdout();
        let mut out = stdout.lock();
        let r = status(&cfg, &store, args.format, Utc::now(), &mut out).await;
        store.close().await;
        r
    })?
}

fn fmt_time(t: DateTime<Utc>) -> String {
    t.format("%Y-%m-%d %H:%M UTC").to_string()
}

fn fmt_stored(s: &str) -> String {
    parse_ts(s).map_or_else(|_| s.to_string(), fmt_time)
}

/// A duration for people: the two largest units (`3d 4h`, `5h 10m`, `2d`, `42s`).
pub fn fmt_age(d: TimeDelta) -> String {
    let s = d.num_seconds();
    let (sign, s) = if s < 0 { ("-", -s) } else { ("", s) };
    let (days, h, m) = (s / 86_400, s % 86_400 / 3600, s % 3600 / 60);
    // The second unit only when it is not zero: "1d", not "1d 0h".
    let two = |a: i64, ua: &str, b: i64, ub: &str| {
        if b == 0 {
            format!("{a}{ua}")
        } else {
            format!("{a}{ua} {b}{ub}")
        }
    };
    let body = if days > 0 {
        two(days, "d", h, "h")
    } else if h > 0 {
        two(h, "h", m, "m")
    } else if m > 0 {
        two(m, "m", s % 60, "s")
    } else {
        format!("{s}s")
    };
    format!("{sign}{body}")
}

/// Writes `rows` under `headers` in columns as wide as their widest cell.
fn write_columns(
    out: &mut dyn Write,
    headers: &[&str],
    rows: &[Vec<String>],
) -> std::io::Result<()> {
    let mut widths: Vec<usize> = headers.iter().map(|h| h.chars().count()).collect();
    for r in rows {
        for (w, c) in widths.iter_mut().zip(r) {
            *w = (*w).max(c.chars().count());
        }
    }
    let line = |cells: Vec<&str>| -> String {
        let mut s = String::new();
        for (i, (c, w)) in cells.iter().zip(&widths).enumerate() {
            if i + 1 == cells.len() {
                s.push_str(c);
            } else {
                s.push_str(c);
                s.push_str(&" ".repeat(w - c.chars().count() + 2));
            }
        }
        s.trim_end().to_string()
    };
    writeln!(out, "{}", line(headers.to_vec()))?;
    for r in rows {
        writeln!(out, "{}", line(r.iter().map(String::as_str).collect()))?;
    }
    Ok(())
}

fn unit_of(s: &AlertState) -> Option<String> {
    s.metric.map(RuleMetric::unit)
}

fn state_json(st: &StoredState) -> Value {
    let s = &st.state;
    json!({
        "id": st.id,
        "structure": s.structure,
        "field": s.field,
        "alert": s.alert,
        "metric": s.metric.map(|m| m.to_string()),
        "level": s.level.name(),
        "phase": s.phase.name(),
        "since": s.since,
        "last_value": s.last_value,
        "unit": unit_of(s),
        "last_epoch_id": s.last_epoch_id,
        "over_count": s.over_count,
        "acknowledged": s.acknowledged.as_ref().map(|a| json!({"by": a.who, "at": a.at, "note": a.note})),
        "updated_at": st.updated_at,
    })
}

fn silence_json(s: &SilenceRow, now: DateTime<Utc>) -> Result<Value, StoreError> {
    Ok(json!({
        "id": s.id,
        "structure": s.structure,
        "field": s.field_id,
        "metric": s.rule_key,
        "starts_at": s.starts_at,
        "ends_at": s.ends_at,
        "status": s.status(now)?.name(),
        "reason": s.reason,
        "created_by": s.created_by,
        "created_at": s.created_at,
        "ended_at": s.ended_at,
        "ended_by": s.ended_by,
    }))
}

/// Checks that `name` is configured or has data; the error lists the configured names.
async fn known_structure(cfg: &Config, store: &Store, name: &str) -> anyhow::Result<()> {
    if cfg.structures.iter().any(|s| s.name == name) {
        return Ok(());
    }
    let mut c = store.conn().await?;
    if structures::by_name(&mut c, name).await?.is_some() {
        return Ok(());
    }
    Err(cfg.structure(name).err().map_or_else(
        || anyhow::anyhow!("no structure is named {name:?}"),
        anyhow::Error::from,
    ))
}

/// `alerts list`: the alert states and silences, as a table or JSON.
pub async fn list(
    cfg: &Config,
    store: &Store,
    args: &ListArgs,
    now: DateTime<Utc>,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    if let Some(name) = &args.structure {
        known_structure(cfg, store, name).await?;
    }
    let mut c = store.conn().await?;
    let states: Vec<StoredState> = alert_states::list(&mut c, args.structure.as_deref())
        .await?
        .into_iter()
        .filter(|s| args.all || matches!(s.state.phase, Phase::Pending | Phase::Firing))
        .collect();
    let mut sil = Vec::new();
    for s in silences::list(&mut c, args.structure.as_deref()).await? {
        let st = s.status(now)?;
        if args.all || matches!(st, SilenceStatus::Active | SilenceStatus::Future) {
            sil.push((s, st));
        }
    }
    drop(c);
    match args.format {
        OpsFormat::Json => {
            let v = json!({
                "alerts": states.iter().map(state_json).collect::<Vec<_>>(),
                "silences": sil.iter().map(|(s, _)| silence_json(s, now)).collect::<Result<Vec<_>, _>>()?,
            });
            serde_json::to_writer_pretty(&mut *out, &v)?;
            writeln!(out)?;
        }
        OpsFormat::Table => {
            if states.is_empty() {
                writeln!(
                    out,
                    "{}",
                    if args.all {
                        "No alert states."
                    } else {
                        "No pending or firing alerts."
                    }
                )?;
            } else {
                let rows: Vec<Vec<String>> = states
                    .iter()
                    .map(|st| {
                        let s = &st.state;
                        vec![
                            st.id.to_string(),
                            s.structure.clone(),
                            s.field.clone().unwrap_or_else(|| "-".into()),
                            s.alert.clone(),
                            s.level.name().into(),
                            s.phase.name().into(),
                            s.since.map_or_else(|| "-".into(), fmt_time),
                            match (s.last_value, s.metric) {
                                (Some(v), Some(m)) => fmt_value(v, m),
                                _ => "-".into(),
                            },
                            s.acknowledged.as_ref().map_or_else(
                                || "-".into(),
                                |a| format!("{} at {}", a.who, fmt_time(a.at)),
                            ),
                        ]
                    })
                    .collect();
                write_columns(
                    out,
                    &[
                        "id",
                        "structure",
                        "field",
                        "alert",
                        "level",
                        "phase",
                        "since",
                        "last value",
                        "acknowledged",
                    ],
                    &rows,
                )?;
            }
            writeln!(out)?;
            if sil.is_empty() {
                writeln!(
                    out,
                    "{}",
                    if args.all {
                        "No silences."
                    } else {
                        "No silences in force."
                    }
                )?;
            } else {
                writeln!(out, "Silences:")?;
                let rows: Vec<Vec<String>> = sil
                    .iter()
                    .map(|(s, st)| {
                        vec![
                            s.id.to_string(),
                            s.structure.clone(),
                            s.field_id.clone().unwrap_or_else(|| "(all)".into()),
                            s.rule_key.clone().unwrap_or_else(|| "(all)".into()),
                            fmt_stored(&s.starts_at),
                            match (&s.ended_at, &s.ended_by) {
                                (Some(at), Some(by)) if *st == SilenceStatus::Ended => {
                                    format!("{} (ended early by {by})", fmt_stored(at))
                                }
                                _ => fmt_stored(&s.ends_at),
                            },
                            st.name().into(),
                            s.created_by.clone(),
                            s.reason.clone(),
                        ]
                    })
                    .collect();
                write_columns(
                    out,
                    &[
                        "id",
                        "structure",
                        "field",
                        "metric",
                        "from",
                        "until",
                        "status",
                        "by",
                        "reason",
                    ],
                    &rows,
                )?;
            }
        }
    }
    Ok(())
}

/// `alerts ack`.
pub async fn ack(
    store: &Store,
    args: &AckArgs,
    now: DateTime<Utc>,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    if args.by.trim().is_empty() {
        anyhow::bail!("--by must name who acknowledges");
    }
    let (st, _) = alert_states::acknowledge(
        store,
        args.id,
        Ack {
            who: args.by.clone(),
            at: now,
            note: args.note.clone(),
        },
    )
    .await?;
    let s = &st.state;
    writeln!(
        out,
        "alert {} ({} {} on {}) acknowledged by {} at {}; it stays {}, without reminders until it resolves",
        st.id,
        s.structure,
        s.alert,
        s.field.as_deref().unwrap_or("the structure"),
        args.by,
        fmt_time(now),
        s.phase.name()
    )?;
    Ok(())
}

/// The end of a silence from `--for` or `--until` (exactly one is given).
fn silence_end(args: &SilenceArgs, now: DateTime<Utc>) -> anyhow::Result<DateTime<Utc>> {
    let end = match (&args.for_, &args.until) {
        (Some(d), None) => {
            let d = crate::alert::parse_duration(d).map_err(|e| anyhow::anyhow!("--for: {e}"))?;
            let d = TimeDelta::from_std(d).map_err(|e| anyhow::anyhow!("--for: {e}"))?;
            now.checked_add_signed(d)
                .ok_or_else(|| anyhow::anyhow!("--for: too long"))?
        }
        (None, Some(u)) => DateTime::parse_from_rfc3339(u)
            .map_err(|e| {
                anyhow::anyhow!(
                    "--until {u:?}: not an RFC 3339 time like 2026-12-20T16:00:00Z: {e}"
                )
            })?
            .to_utc(),
        _ => anyhow::bail!("give exactly one of --for and --until"),
    };
    if end <= now {
        anyhow::bail!(
            "the silence would end at {}, which is not in the future",
            fmt_time(end)
        );
    }
    Ok(end)
}

/// `alerts silence`.
pub async fn silence(
    cfg: &Config,
    store: &Store,
    args: &SilenceArgs,
    now: DateTime<Utc>,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    let st = cfg.structure(&args.structure)?;
    if args.by.trim().is_empty() || args.reason.trim().is_empty() {
        anyhow::bail!("--by and --reason must not be empty: they are recorded with the silence");
    }
    let end = silence_end(args, now)?;
    let mut tx = store.begin(FailAt::never()).await?;
    // A structure not ingested yet gets its row as the daemon would create it, so a silence set
    // before the first scan holds for it.
    let srow = match tx.structure_by_name(&st.name).await? {
        Some(r) => r,
        None => {
            tx.upsert_structure(&st.name, &serde_json::to_string(st)?, &store::ts(now))
                .await?
        }
    };
    if let (Some(field), Some((_, grid))) = (&args.field, srow.frame_grid()?)
        && !grid.fields.iter().any(|f| &f.id == field)
    {
        anyhow::bail!(
            "structure {} has no field {field:?} (ids look like 002_005; `damwatch report --structure {}` lists them)",
            st.name,
            st.name
        );
    }
    let id = silences::insert(
        tx.conn()?,
        &NewSilence {
            structure_id: srow.id,
            field: args.field.clone(),
            metric: args.metric,
            starts_at: now,
            ends_at: end,
            reason: args.reason.clone(),
            created_by: args.by.clone(),
            created_at: now,
        },
    )
    .await?;
    tx.commit().await?;
    writeln!(
        out,
        "silence {id}: {} {}{} muted from {} until {} ({}); alerts are still evaluated and recorded",
        st.name,
        args.field
            .as_deref()
            .map_or_else(|| "every field".to_string(), |f| format!("field {f}")),
        args.metric
            .map_or_else(|| ", every metric".to_string(), |m| format!(", metric {m}")),
        fmt_time(now),
        fmt_time(end),
        fmt_age(end - now)
    )?;
    Ok(())
}

/// `alerts unsilence`.
pub async fn unsilence(
    store: &Store,
    args: &UnsilenceArgs,
    now: DateTime<Utc>,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    if args.by.trim().is_empty() {
        anyhow::bail!("--by must name who ends the silence");
    }
    let mut tx = store.begin(FailAt::never()).await?;
    let Some(row) = silences::by_id(tx.conn()?, args.id).await? else {
        anyhow::bail!(
            "there is no silence {} (`damwatch alerts list --all` shows every id)",
            args.id
        );
    };
    if !silences::end(tx.conn()?, args.id, &args.by, now).await? {
        let st = row.status(now)?;
        anyhow::bail!(
            "silence {} is already {} (since {}): nothing to end",
            args.id,
            st.name(),
            fmt_time(row.effective_end()?)
        );
    }
    tx.commit().await?;
    writeln!(
        out,
        "silence {} ({}) ended by {} at {}; emails are sent again",
        args.id,
        row.structure,
        args.by,
        fmt_time(now)
    )?;
    Ok(())
}

/// One structure's line of `status`.
#[derive(Debug, Clone, serde::Serialize)]
struct StructureStatus {
    structure: String,
    last_epoch: Option<Value>,
    last_accepted_epoch_id: Option<i64>,
    expect_every_s: Option<u64>,
    overdue: bool,
    overdue_by_s: Option<i64>,
    firing: usize,
    firing_acknowledged: usize,
    /// Firing at level alarm (of `firing`).
    firing_alarm: usize,
    pending: usize,
    outbox_pending: i64,
    outbox_failed: i64,
    oldest_pending_email_at: Option<String>,
    oldest_pending_email_age_s: Option<i64>,
    last_epoch_error: Option<Value>,
    last_email_error: Option<String>,
    /// `heartbeat_every`, seconds.
    heartbeat_every_s: Option<u64>,
    /// The last heartbeat email: when it was queued and its outbox status.
    last_heartbeat: Option<Value>,
    /// Why the configured reference is not the structure's reference (the daemon processes
    /// none of its scans meanwhile); `None` when it is, or none is configured.
    reference_problem: Option<String>,
    /// Configured recipients the mail server refused for good in the latest email addressed
    /// to them (see [`recipient_progress`]).
    recipients_refused: Vec<RefusedRecipient>,
    /// Recipients of emails delivered to the others that the server refused for now: retried.
    recipients_waiting: Vec<WaitingRecipient>,
}

/// A configured recipient the mail server refused for good (`refused_to` of the outbox).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
struct RefusedRecipient {
    address: String,
    /// As recorded: `address (code text)`.
    reply: String,
    /// Emails to it refused in a row, up to the latest.
    emails: usize,
    /// When the first of those was sent (or given up on).
    since: String,
    /// When the latest was.
    last_at: String,
}

/// A recipient an email still waits for after it went to the others (`pending_to`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
struct WaitingRecipient {
    address: String,
    /// Emails waiting for it.
    emails: usize,
    /// The last attempt's error (the server's reply to it, among others).
    last_error: Option<String>,
}

crate::store::from_row! {
    /// One outbox row, for [`recipient_progress`].
    #[derive(Debug)]
    struct Progress {
        recipients_json: String,
        status: String,
        pending_to: Option<String>,
        refused_to: Option<String>,
        last_error: Option<String>,
        at: String,
    }
}

/// How many of a structure's latest attempted emails [`recipient_progress`] reads: enough for
/// years of alerts and heartbeats to every configured address, few enough to stay quick.
const PROGRESS_EMAILS: i64 = 500;

/// The address of a recipient as stored (`Name <a@b>` or `a@b`), lowercase.
fn address_of(r: &str) -> String {
    r.parse::<Mailbox>()
        .map(|m| m.email.to_string())
        .unwrap_or_else(|_| r.trim().to_string())
        .to_lowercase()
}

/// Which configured recipients (`configured`) of a structure's emails the mail server refuses:
/// from its latest attempted emails, newest first (`rows`), each address decided by the latest
/// email that reached a verdict for it. Refused for good there (`refused_to`): refused, with
/// the emails refused in a row up to it. Delivered there: nothing to say. Still waiting for it
/// after the others got it (`pending_to`): waiting. An email not delivered to anyone yet, or
/// given up on as a whole, decides nothing (the outbox counts and `email error` say it).
fn recipient_progress(
    rows: &[Progress],
    configured: &[String],
) -> (Vec<RefusedRecipient>, Vec<WaitingRecipient>) {
    enum Verdict {
        Delivered,
        Refused(RefusedRecipient, bool),
        Waiting(WaitingRecipient),
    }
    let mut verdicts: std::collections::BTreeMap<String, Verdict> = Default::default();
    for row in rows {
        let to: Vec<String> = serde_json::from_str::<Vec<String>>(&row.recipients_json)
            .unwrap_or_default()
            .iter()
            .map(|r| address_of(r))
            .collect();
        let refused: Vec<(String, &str)> = row
            .refused_to
            .iter()
            .flat_map(|r| r.lines())
            .map(|l| (address_of(l.split(" (").next().unwrap_or(l)), l))
            .collect();
        let pending: Option<Vec<String>> = row
            .pending_to
            .as_deref()
            .and_then(|p| serde_json::from_str::<Vec<String>>(p).ok())
            .map(|v| v.iter().map(|r| address_of(r)).collect());
        for a in to.iter().filter(|a| configured.contains(a)) {
            let refusal = refused.iter().find(|(r, _)| r == a).map(|(_, l)| *l);
            match verdicts.get_mut(a) {
                // A streak of refusals goes back until an email that was not refused.
                Some(Verdict::Refused(r, open)) if *open => match refusal {
                    Some(_) => {
                        r.emails += 1;
                        r.since = row.at.clone();
                    }
                    None => *open = false,
                },
                Some(Verdict::Waiting(w))
                    if row.status == "pending"
                        && pending.as_ref().is_some_and(|p| p.contains(a)) =>
                {
                    w.emails += 1;
                }
                Some(_) => {}
                None => {
                    let verdict = if let Some(line) = refusal {
                        Verdict::Refused(
                            RefusedRecipient {
                                address: a.clone(),
                                reply: line.to_string(),
                                emails: 1,
                                since: row.at.clone(),
                                last_at: row.at.clone(),
                            },
                            true,
                        )
                    } else if row.status == "sent" {
                        Verdict::Delivered
                    } else if row.status == "pending"
                        && let Some(p) = &pending
                    {
                        if p.contains(a) {
                            Verdict::Waiting(WaitingRecipient {
                                address: a.clone(),
                                emails: 1,
                                last_error: row.last_error.clone(),
                            })
                        } else {
                            Verdict::Delivered
                        }
                    } else {
                        continue;
                    };
                    verdicts.insert(a.clone(), verdict);
                }
            }
        }
    }
    let (mut refused, mut waiting) = (Vec::new(), Vec::new());
    for v in verdicts.into_values() {
        match v {
            Verdict::Refused(r, _) => refused.push(r),
            Verdict::Waiting(w) => waiting.push(w),
            Verdict::Delivered => {}
        }
    }
    (refused, waiting)
}

/// Why `st`'s configured reference is not its reference (`taken`: the stored row has one):
/// the file's problem as it is now, else the failed epoch it was recorded as, else that it
/// was not processed yet. `None` when it is the reference or none is configured.
async fn reference_problem(
    c: &mut sqlx::SqliteConnection,
    st: &crate::config::StructureConfig,
    srow: Option<&store::StructureRow>,
) -> anyhow::Result<Option<String>> {
    // Only the daemon takes it, and only for a structure it watches.
    let (Some(path), Some(_)) = (&st.reference, &st.drop) else {
        return Ok(None);
    };
    if srow.is_some_and(|s| s.reference_epoch_id.is_some()) {
        return Ok(None);
    }
    let file = match std::fs::metadata(path) {
        Ok(m) if !m.is_file() => Some("is not a file".to_string()),
        Ok(_) => std::fs::File::open(path)
            .err()
            .map(|e| format!("cannot be read: {e}")),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Some("does not exist".to_string()),
        Err(e) => Some(format!("cannot be read: {e}")),
    };
    let failed: Option<(i64, Option<String>)> = match (&file, srow) {
        (None, Some(s)) => sqlx::query_as(
            "SELECT id, error FROM epochs WHERE structure_id = ? AND file_path = ? \
             AND status <> 'accepted' ORDER BY id DESC LIMIT 1",
        )
        .bind(s.id)
        .bind(path.display().to_string())
        .fetch_optional(&mut *c)
        .await
        .context("reading the configured reference's failed epoch")?,
        _ => None,
    };
    let why = match (file, failed) {
        (Some(f), _) => format!("{} {f}", path.display()),
        (None, Some((id, e))) => format!(
            "{} failed as epoch {id}: {}",
            path.display(),
            e.as_deref().unwrap_or("no reason was recorded")
        ),
        (None, None) => format!(
            "{} is not processed yet (the daemon takes it at its start, or at a rescan if it \
             could not then: see the journal)",
            path.display()
        ),
    };
    Ok(Some(why))
}

async fn last_epoch(
    conn: &mut sqlx::SqliteConnection,
    structure_id: i64,
    accepted_only: bool,
) -> Result<Option<epochs::EpochRow>, StoreError> {
    let sql = if accepted_only {
        "SELECT * FROM epochs WHERE structure_id = ? AND status = 'accepted' \
         ORDER BY processed_at DESC, id DESC LIMIT 1"
    } else {
        "SELECT * FROM epochs WHERE structure_id = ? ORDER BY processed_at DESC, id DESC LIMIT 1"
    };
    sqlx::query_as::<_, epochs::EpochRow>(sql)
        .bind(structure_id)
        .fetch_optional(conn)
        .await
        .map_err(|source| StoreError::Sql {
            what: "reading the last epoch",
            source,
        })
}

async fn structure_status(
    store: &Store,
    st: &crate::config::StructureConfig,
    now: DateTime<Utc>,
) -> anyhow::Result<StructureStatus> {
    let mut s = StructureStatus {
        structure: st.name.clone(),
        last_epoch: None,
        last_accepted_epoch_id: None,
        expect_every_s: st.expect_every.map(|d| d.as_secs()),
        overdue: false,
        overdue_by_s: None,
        firing: 0,
        firing_acknowledged: 0,
        firing_alarm: 0,
        pending: 0,
        outbox_pending: 0,
        outbox_failed: 0,
        oldest_pending_email_at: None,
        oldest_pending_email_age_s: None,
        last_epoch_error: None,
        last_email_error: None,
        heartbeat_every_s: st.heartbeat_every.map(|d| d.as_secs()),
        last_heartbeat: None,
        reference_problem: None,
        recipients_refused: Vec::new(),
        recipients_waiting: Vec::new(),
    };
    let mut c = store.conn().await?;
    let srow = structures::by_name(&mut c, &st.name).await?;
    s.reference_problem = reference_problem(&mut c, st, srow.as_ref()).await?;
    let Some(srow) = srow else {
        return Ok(s);
    };
    let heartbeat: Option<(String, String)> = sqlx::query_as(
        "SELECT created_at, status FROM outbox WHERE structure_id = ? AND message_id LIKE ? \
         ORDER BY id DESC LIMIT 1",
    )
    .bind(srow.id)
    .bind(crate::alert::heartbeat::HEARTBEAT_MESSAGE_ID_LIKE)
    .fetch_optional(&mut *c)
    .await
    .context("reading the last heartbeat email")?;
    if let Some((at, status)) = heartbeat {
        let age = (now - parse_ts(&at)?).num_seconds();
        s.last_heartbeat = Some(json!({"queued_at": at, "age_s": age, "status": status}));
    }
    if let Some(e) = last_epoch(&mut c, srow.id, false).await? {
        let acquired = parse_ts(&e.acquired_at)?;
        s.last_epoch = Some(json!({
            "id": e.id,
            "status": e.status,
            "acquired_at": e.acquired_at,
            "processed_at": e.processed_at,
            "age_s": (now - acquired).num_seconds(),
        }));
    }
    // The same clock as the daemon's overdue check: the processing time of the last accepted
    // epoch (when it arrived), not its acquisition time; with none yet, when the structure was
    // first watched.
    let since = match last_epoch(&mut c, srow.id, true).await? {
        Some(a) => {
            s.last_accepted_epoch_id = Some(a.id);
            a.processed_at
        }
        None => srow.created_at.clone(),
    };
    if let Some(every) = st.expect_every.and_then(|d| TimeDelta::from_std(d).ok()) {
        let late = now - parse_ts(&since)? - every;
        if late > TimeDelta::zero() {
            s.overdue = true;
            s.overdue_by_s = Some(late.num_seconds());
        }
    }
    let failed: Option<(i64, String, Option<String>, String)> = sqlx::query_as(
        "SELECT id, status, error, processed_at FROM epochs WHERE structure_id = ? \
         AND status <> 'accepted' ORDER BY processed_at DESC, id DESC LIMIT 1",
    )
    .bind(srow.id)
    .fetch_optional(&mut *c)
    .await
    .context("reading the last failed epoch")?;
    s.last_epoch_error = failed.map(|(id, status, error, at)| {
        json!({"epoch_id": id, "status": status, "error": error, "at": at})
    });
    for st in alert_states::list(&mut c, Some(&st.name)).await? {
        match st.state.phase {
            Phase::Firing => {
                s.firing += 1;
                if st.state.acknowledged.is_some() {
                    s.firing_acknowledged += 1;
                }
                if st.state.level == crate::alert::rules::Level::Alarm {
                    s.firing_alarm += 1;
                }
            }
            Phase::Pending => s.pending += 1,
            Phase::Inactive | Phase::Resolved => {}
        }
    }
    let backlog =
        crate::store::alerts::outbox_backlog(&mut c, OutboxScope::Structure(srow.id)).await?;
    s.outbox_pending = backlog.pending;
    s.outbox_failed = backlog.failed;
    if let Some(o) = backlog.oldest_pending {
        s.oldest_pending_email_age_s = Some((now - parse_ts(&o)?).num_seconds());
        s.oldest_pending_email_at = Some(o);
    }
    s.last_email_error = sqlx::query_scalar(
        "SELECT last_error FROM outbox WHERE structure_id = ? AND status <> 'sent' \
         AND last_error IS NOT NULL ORDER BY id DESC LIMIT 1",
    )
    .bind(srow.id)
    .fetch_optional(&mut *c)
    .await
    .context("reading the last email error")?;
    if let Some(lists) = &st.recipient_lists {
        let mut configured: Vec<String> = lists
            .warning
            .iter()
            .chain(&lists.alarm)
            .map(|m| m.email.to_string().to_lowercase())
            .collect();
        configured.sort();
        configured.dedup();
        let rows: Vec<Progress> = sqlx::query_as(
            "SELECT recipients_json, status, pending_to, refused_to, last_error, \
             COALESCE(sent_at, created_at) AS at FROM outbox \
             WHERE structure_id = ? AND attempts > 0 ORDER BY id DESC LIMIT ?",
        )
        .bind(srow.id)
        .bind(PROGRESS_EMAILS)
        .fetch_all(&mut *c)
        .await
        .context("reading the recipients of the last emails")?;
        (s.recipients_refused, s.recipients_waiting) = recipient_progress(&rows, &configured);
    }
    Ok(s)
}

/// The state of the daemon's latest run, as `status` says it, and the age of its last sign of
/// life in seconds: `stopped` (a clean stop), `running` (seen within two time-driven check
/// intervals and a minute), `not_seen` (older than that without a clean stop: it died, or it
/// is stuck).
fn daemon_state(
    cfg: &Config,
    r: &crate::store::runs::RunRow,
    now: DateTime<Utc>,
) -> anyhow::Result<(&'static str, i64)> {
    let age = (now - store::parse_ts(&r.last_seen_at)?).num_seconds();
    let limit = 2 * crate::daemon::tick_interval(cfg).as_secs() + 60;
    let state = if r.stopped_at.is_some() {
        "stopped"
    } else if age <= i64::try_from(limit).unwrap_or(i64::MAX) {
        "running"
    } else {
        "not_seen"
    };
    Ok((state, age))
}

/// `status`: per configured structure, the last epoch, whether it is overdue, the alerts, the
/// outbox backlog and the last errors.
pub async fn status(
    cfg: &Config,
    store: &Store,
    format: OpsFormat,
    now: DateTime<Utc>,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    let mut all = Vec::new();
    for st in &cfg.structures {
        all.push(structure_status(store, st, now).await?);
    }
    // Emails not tied to a structure (none today, but the column allows it).
    let other =
        crate::store::alerts::outbox_backlog(&mut *store.conn().await?, OutboxScope::NoStructure)
            .await?;
    let (other_pending, other_failed) = (other.pending, other.failed);
    let backup = crate::store::backup::last(&mut *store.conn().await?)
        .await
        .context("reading the last backup")?;
    let backup_age = |b: &crate::store::backup::BackupRow| {
        store::parse_ts(&b.finished_at).map(|t| (now - t).num_seconds())
    };
    let run = crate::store::runs::latest(&mut *store.conn().await?, 1)
        .await
        .context("reading the daemon's runs")?
        .pop();
    let daemon = run
        .as_ref()
        .map(|r| daemon_state(cfg, r, now).map(|(state, age)| (r, state, age)))
        .transpose()?;
    let last_email = crate::store::alerts::last_sent(&mut *store.conn().await?).await?;
    match format {
        OpsFormat::Json => {
            let last_backup = match &backup {
                None => Value::Null,
                Some(b) => json!({
                    "path": b.path,
                    "size_bytes": b.size_bytes,
                    "epochs": b.epochs,
                    "last_processed_at": b.last_processed_at,
                    "finished_at": b.finished_at,
                    "age_s": backup_age(b)?,
                }),
            };
            let v = json!({
                "now": store::ts(now),
                "database": store.path().display().to_string(),
                "last_backup": last_backup,
                "daemon": daemon.as_ref().map(|(r, state, age)| {
                    json!({
                        "state": state,
                        "host": r.host,
                        "damwatch_version": r.damwatch_version,
                        "started_at": r.started_at,
                        "last_seen_at": r.last_seen_at,
                        "last_seen_age_s": age,
                        "stopped_at": r.stopped_at,
                    })
                }),
                "structures": all,
                "outbox_other": {"pending": other_pending, "failed": other_failed},
                "last_email": last_email,
            });
            serde_json::to_writer_pretty(&mut *out, &v)?;
            writeln!(out)?;
        }
        OpsFormat::Table => {
            writeln!(
                out,
                "damwatch status at {} (database {})",
                fmt_time(now),
                store.path().display()
            )?;
            match &daemon {
                Some((r, state, age)) => {
                    let seen = fmt_age(TimeDelta::seconds(*age));
                    match *state {
                        "stopped" => writeln!(
                            out,
                            "daemon          stopped cleanly at {} (started {} on {}, version {})",
                            fmt_stored(r.stopped_at.as_deref().unwrap_or("")),
                            fmt_stored(&r.started_at),
                            r.host,
                            r.damwatch_version
                        )?,
                        "running" => writeln!(
                            out,
                            "daemon          running since {} on {} (version {}), seen {seen} ago",
                            fmt_stored(&r.started_at),
                            r.host,
                            r.damwatch_version
                        )?,
                        _ => writeln!(
                            out,
                            "daemon          NOT SEEN for {seen}: started {} on {} and not stopped cleanly; it may have died (`systemctl status damwatch`)",
                            fmt_stored(&r.started_at),
                            r.host
                        )?,
                    }
                }
                None => writeln!(out, "daemon          never started on this database")?,
            }
            match &backup {
                None => writeln!(
                    out,
                    "last backup     none recorded (`damwatch backup`, damwatch-backup.timer)"
                )?,
                Some(b) => writeln!(
                    out,
                    "last backup     {} ({} ago): {}, {:.1} MB, {} epochs",
                    fmt_stored(&b.finished_at),
                    fmt_age(TimeDelta::seconds(backup_age(b)?)),
                    b.path,
                    b.size_bytes as f64 / 1e6,
                    b.epochs
                )?,
            }
            match &last_email {
                None => writeln!(out, "last email      none sent yet")?,
                Some(l) => {
                    let when = format!(
                        "{} ({} ago)",
                        fmt_stored(&l.sent_at),
                        fmt_age(now - parse_ts(&l.sent_at)?)
                    );
                    match &l.first_relay_error {
                        Some(why) => writeln!(
                            out,
                            "last email      {when}, through the FALLBACK relay: the first relay failed: {why}"
                        )?,
                        None if cfg.smtp.as_ref().is_some_and(|s| s.fallback.is_some()) => {
                            writeln!(out, "last email      {when}, through the first relay")?
                        }
                        None => writeln!(out, "last email      {when}")?,
                    }
                }
            }
            for s in &all {
                writeln!(out)?;
                writeln!(out, "{}", s.structure)?;
                if let Some(p) = &s.reference_problem {
                    writeln!(
                        out,
                        "  reference     NOT TAKEN: {p}; none of its scans is processed until it is"
                    )?;
                }
                match &s.last_epoch {
                    None => writeln!(out, "  last epoch    none yet")?,
                    Some(e) => writeln!(
                        out,
                        "  last epoch    {} {}, acquired {} ({} ago), processed {}",
                        e["id"],
                        e["status"].as_str().unwrap_or("?"),
                        fmt_stored(e["acquired_at"].as_str().unwrap_or("")),
                        fmt_age(TimeDelta::seconds(e["age_s"].as_i64().unwrap_or(0))),
                        fmt_stored(e["processed_at"].as_str().unwrap_or(""))
                    )?,
                }
                let every = s
                    .expect_every_s
                    .map(|x| fmt_age(TimeDelta::seconds(i64::try_from(x).unwrap_or(i64::MAX))));
                match (&every, s.overdue_by_s, s.last_accepted_epoch_id) {
                    (None, _, _) => writeln!(out, "  expected      (no expect_every)")?,
                    (Some(e), Some(late), _) => writeln!(
                        out,
                        "  expected      every {e}: OVERDUE by {}",
                        fmt_age(TimeDelta::seconds(late))
                    )?,
                    (Some(e), None, None) => {
                        writeln!(out, "  expected      every {e}: no accepted epoch yet")?
                    }
                    (Some(e), None, Some(_)) => {
                        writeln!(out, "  expected      every {e}: on time")?
                    }
                }
                if let Some(every) = s.heartbeat_every_s {
                    let every =
                        fmt_age(TimeDelta::seconds(i64::try_from(every).unwrap_or(i64::MAX)));
                    match &s.last_heartbeat {
                        None => writeln!(out, "  heartbeat     every {every}: none sent yet")?,
                        Some(h) => writeln!(
                            out,
                            "  heartbeat     every {every}: last queued {} ({} ago), {}",
                            fmt_stored(h["queued_at"].as_str().unwrap_or("")),
                            fmt_age(TimeDelta::seconds(h["age_s"].as_i64().unwrap_or(0))),
                            match h["status"].as_str() {
                                Some("sent") => "delivered",
                                Some("failed") => "REFUSED by the mail server",
                                _ => "NOT YET DELIVERED",
                            }
                        )?,
                    }
                }
                writeln!(
                    out,
                    "  alerts        {} firing ({} acknowledged), {} pending",
                    s.firing, s.firing_acknowledged, s.pending
                )?;
                writeln!(
                    out,
                    "  outbox        {} pending{}, {} failed",
                    s.outbox_pending,
                    s.oldest_pending_email_age_s
                        .map_or_else(String::new, |a| format!(
                            " (oldest {} ago)",
                            fmt_age(TimeDelta::seconds(a))
                        )),
                    s.outbox_failed
                )?;
                if let Some(e) = &s.last_epoch_error {
                    writeln!(
                        out,
                        "  last failure  epoch {} {} at {}: {}",
                        e["epoch_id"],
                        e["status"].as_str().unwrap_or("?"),
                        fmt_stored(e["at"].as_str().unwrap_or("")),
                        e["error"].as_str().unwrap_or("(no reason recorded)")
                    )?;
                }
                if let Some(e) = &s.last_email_error {
                    writeln!(out, "  email error   {e}")?;
                }
                for r in &s.recipients_refused {
                    writeln!(
                        out,
                        "  REFUSED       {}: the mail server refused it {} (since {}); correct it in [structure.recipients]",
                        r.reply,
                        if r.emails == 1 {
                            "the last email".to_string()
                        } else {
                            format!("the last {} emails", r.emails)
                        },
                        fmt_stored(&r.since)
                    )?;
                }
                for w in &s.recipients_waiting {
                    writeln!(
                        out,
                        "  not yet to    {}: {} delivered to the others, retried for it{}",
                        w.address,
                        if w.emails == 1 {
                            "1 email".to_string()
                        } else {
                            format!("{} emails", w.emails)
                        },
                        w.last_error
                            .as_deref()
                            .map_or_else(String::new, |e| format!(" ({e})"))
                    )?;
                }
            }
            if other_pending + other_failed > 0 {
                writeln!(out)?;
                writeln!(
                    out,
                    "other emails  {other_pending} pending, {other_failed} failed"
                )?;
            }
        }
    }
    Ok(())
}

/// What to do about a failed test email: one line naming the config keys to check.
pub fn send_advice(e: &SendError, smtp: &Smtp) -> String {
    send_advice_in(e, smtp, "smtp")
}

/// [`send_advice`] for the relay configured in `section` (`smtp` or `smtp.fallback`).
pub fn send_advice_in(e: &SendError, smtp: &Smtp, section: &str) -> String {
    let password = smtp.password_file.as_ref().map_or_else(
        || {
            format!(
                "the systemd credential {} ($CREDENTIALS_DIRECTORY/{0})",
                smtp::CREDENTIAL_NAME
            )
        },
        |p| format!("{section}.password_file ({})", p.display()),
    );
    match (e.stage, e.code) {
        (Stage::Auth, _) => format!(
            "the server refused the login: check {section}.username ({:?}) and the password in {password}",
            smtp.username.as_deref().unwrap_or("")
        ),
        (Stage::Message, Some(530)) => format!("the server requires a login: set {section}.username and {section}.password_file (or the systemd credential)"),
        (Stage::Starttls, _) => format!("the encrypted connection failed: check {section}.tls (starttls on port 587, tls on 465) and {section}.ca_file if the server uses its own CA"),
        (Stage::Connect, _) if e.class == FailureClass::Permanent => format!("the TLS handshake failed: check {section}.tls (tls on port 465, starttls on 587) and {section}.ca_file"),
        (Stage::Connect, _) => format!(
            "the server {}:{} could not be reached: check {section}.host and {section}.port, the network and firewall, and that the mail server runs",
            smtp.host, smtp.port
        ),
        (Stage::Message, _) if e.class == FailureClass::Transient => "the server refused for now: try again later; if it persists, ask the mail server's administrator".to_string(),
        (Stage::Message, _) => "the server refused the sender or a recipient: check smtp.from (an address this account may send as) and the recipient addresses".to_string(),
        (Stage::File, _) => "check smtp.outbox_dir: it must exist or be creatable, and be writable by the damwatch user".to_string(),
    }
}

fn setup_advice(e: &SetupError) -> String {
    match e {
        SetupError::Password { .. } => "check smtp.password_file: the file must exist, be readable by the damwatch user and hold only the password".to_string(),
        SetupError::NoPassword => format!("set smtp.password_file, or provide the systemd credential {}", smtp::CREDENTIAL_NAME),
        SetupError::CaFile { .. } => "check smtp.ca_file: it must be a readable PEM certificate".to_string(),
        SetupError::Tls { .. } => "check smtp.host and smtp.tls".to_string(),
    }
}

/// Sends the test email with the configured `[smtp]`; returns what to print on success, or an
/// error whose last line says what to do.
pub async fn test_email(cfg: &Config, args: &TestEmailArgs) -> anyhow::Result<String> {
    let Some(smtp) = &cfg.smtp else {
        anyhow::bail!(
            "{} has no [smtp] section: nothing to test (`damwatch print-config` shows one)",
            cfg.source.display()
        );
    };
    let to: Vec<Mailbox> = if args.to.is_empty() {
        cfg.all_recipients()
    } else {
        args.to
            .iter()
            .map(|t| {
                t.parse::<Mailbox>()
                    .map_err(|e| anyhow::anyhow!("--to {t:?}: not an email address: {e}"))
            })
            .collect::<anyhow::Result<_>>()?
    };
    if to.is_empty() {
        anyhow::bail!("no structure has recipients configured: give --to ADDR");
    }
    let mailer = Mailer::new(smtp).map_err(|e| {
        anyhow::anyhow!("test email not sent: {e}\nwhat to do: {}", setup_advice(&e))
    })?;
    let names: Vec<String> = to.iter().map(|m| m.email.to_string()).collect();
    let Some(fallback) = mailer.fallback() else {
        let message = smtp::test_message(smtp, &to, Utc::now(), "")?;
        return match mailer.send(&message).await {
            Ok(reply) => Ok(format!(
                "test email to {} accepted\nthe server said: {} {}",
                names.join(", "),
                reply.code,
                reply.text
            )),
            Err(e) => Err(anyhow::anyhow!(
                "test email to {} not sent: {e}\nwhat to do: {}",
                names.join(", "),
                send_advice(&e, smtp)
            )),
        };
    };
    // With [smtp.fallback]: each relay on its own (the recipients get two test emails), so
    // that a broken one shows before an alarm needs it.
    let mut lines = Vec::new();
    let mut ok = true;
    for (which, m, conf, section, id) in [
        ("the first relay", &mailer, smtp, "smtp", ""),
        (
            "the fallback relay",
            fallback,
            fallback.config(),
            "smtp.fallback",
            "fallback.",
        ),
    ] {
        // A message of its own: its own Message-ID (a mail system may drop a second email
        // with the same one as a duplicate), also when both are built in one millisecond.
        let message = smtp::test_message(smtp, &to, Utc::now(), id)?;
        match m.send_here(message.envelope(), &message.formatted()).await {
            Ok(reply) => lines.push(format!(
                "test email to {} through {which} ({}) accepted\nthe server said: {} {}",
                names.join(", "),
                m.server(),
                reply.code,
                reply.text
            )),
            Err(e) => {
                ok = false;
                lines.push(format!(
                    "test email to {} through {which} ({}) not sent: {e}\nwhat to do: {}",
                    names.join(", "),
                    m.server(),
                    send_advice_in(&e, conf, section)
                ));
            }
        }
    }
    let text = lines.join("\n");
    if ok {
        Ok(text)
    } else {
        Err(anyhow::anyhow!("{text}"))
    }
}

/// Runs `damwatch test-email`.
pub fn run_test_email(config: &Path, args: &TestEmailArgs) -> anyhow::Result<()> {
    let cfg = Config::load(config)?;
    let text = block_on(test_email(&cfg, args))??;
    crate::print_out(&format!("{text}\n"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ages_show_the_two_largest_units_and_drop_a_zero_second() {
        let cases = [
            (0, "0s"),
            (42, "42s"),
            (60, "1m"),
            (61, "1m 1s"),
            (3600 * 5 + 600, "5h 10m"),
            (86_400, "1d"),
            (86_400 * 3 + 3600 * 4 + 59, "3d 4h"),
            (-90, "-1m 30s"),
        ];
        for (s, want) in cases {
            assert_eq!(fmt_age(TimeDelta::seconds(s)), want, "{s} s");
        }
    }
}
