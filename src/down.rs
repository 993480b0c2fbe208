//! `damwatch notify-down`: the email saying that the daemon itself stopped.
//!
//! Every other email of damwatch is sent by the running daemon. When the daemon dies (a
//! crash, systemd's watchdog killing a hung process, the out-of-memory killer, a start that
//! fails because the database or the configuration is broken), nobody would hear of it until
//! someone missed the weekly heartbeat. So `damwatch.service` names `damwatch-down.service` in
//! `OnFailure=`: systemd starts it when the daemon fails, at every failure from systemd 254 on
//! (a unit then passes through the failed state before each automatic restart), and with
//! older versions only when it gives up restarting (`start-limit-hit`). It runs this command, which reads the
//! configuration, sends one plain-text email directly through `[smtp]` to every recipient of
//! every structure (alarm lists first), and exits non-zero when the server did not accept it.
//!
//! In: `$MONITOR_SERVICE_RESULT`, `$MONITOR_EXIT_CODE`, `$MONITOR_EXIT_STATUS`,
//! `$MONITOR_INVOCATION_ID` and `$MONITOR_UNIT`, which systemd (since version 251) passes to a
//! unit started by `OnFailure=` (each optional: without them the email says the cause is
//! unknown), and, read-only and within [`DB_LIMIT`], the database: each structure's last
//! accepted epoch and the files the dead run had in hand (`file_attempts`). A database that
//! cannot be read is said in the email; the email is sent all the same.

use std::path::Path;
use std::time::Duration;

use chrono::{DateTime, Utc};
use lettre::Message;
use lettre::message::Mailbox;

use crate::alert::smtp::Mailer;
use crate::config::Config;
use crate::last_good::LastGood;

/// How long the database may take to answer before the email is sent without its part.
pub const DB_LIMIT: Duration = Duration::from_secs(10);

/// `damwatch notify-down` options.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct NotifyDownArgs {
    /// The unit that stopped (default: `$MONITOR_UNIT`, else damwatch.service).
    #[arg(long, value_name = "UNIT")]
    pub unit: Option<String>,
    /// Write the email to standard output instead of sending it.
    #[arg(long)]
    pub print: bool,
}

/// How the unit stopped, as systemd tells the `OnFailure=` unit.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Stopped {
    /// The unit (`damwatch.service`).
    pub unit: String,
    /// `$MONITOR_SERVICE_RESULT`: `exit-code`, `signal`, `core-dump`, `watchdog`, `timeout`,
    /// `oom-kill`, `start-limit-hit`, ...
    pub result: Option<String>,
    /// `$MONITOR_EXIT_CODE`: `exited`, `killed` or `dumped`.
    pub exit_code: Option<String>,
    /// `$MONITOR_EXIT_STATUS`: the exit status, or the signal's name.
    pub exit_status: Option<String>,
    /// `$MONITOR_INVOCATION_ID`: selects that run's lines in the journal.
    pub invocation: Option<String>,
}

impl Stopped {
    /// From systemd's `$MONITOR_*` variables; `unit` overrides `$MONITOR_UNIT`.
    pub fn from_env(unit: Option<&str>) -> Self {
        let var = |name: &str| std::env::var(name).ok().filter(|v| !v.trim().is_empty());
        Stopped {
            unit: unit
                .map(str::to_string)
                .or_else(|| var("MONITOR_UNIT"))
                .unwrap_or_else(|| "damwatch.service".to_string()),
            result: var("MONITOR_SERVICE_RESULT"),
            exit_code: var("MONITOR_EXIT_CODE"),
            exit_status: var("MONITOR_EXIT_STATUS"),
            invocation: var("MONITOR_INVOCATION_ID"),
        }
    }

    /// True when systemd gave up restarting the unit.
    pub fn given_up(&self) -> bool {
        self.result.as_deref() == Some("start-limit-hit")
    }

    /// True when the daemon exited because its configuration cannot be used
    /// ([`crate::config::EXIT_CONFIG`]): systemd does not restart it then
    /// (`RestartPreventExitStatus=`).
    pub fn config_unusable(&self) -> bool {
        self.result.as_deref() == Some("exit-code")
            && self.exit_status.as_deref() == Some(&crate::config::EXIT_CONFIG.to_string())
    }

    /// The cause in words.
    pub fn cause(&self) -> String {
        let status = self.exit_status.as_deref().unwrap_or("?");
        match self.result.as_deref() {
            None => "unknown (systemd did not say; see the journal)".to_string(),
            Some("exit-code") if self.config_unusable() => format!(
                "it exited with status {status}: its configuration cannot be used (systemd does \
                 not restart it for this: the same file would fail again)"
            ),
            Some("exit-code") => format!("it exited with status {status} (an error it reported)"),
            Some("signal") => format!("it was ended by signal {status}"),
            Some("core-dump") => format!("it crashed (signal {status}, core dumped)"),
            Some("watchdog") => "systemd's watchdog killed it: it stopped answering (a hang, or \
                                 a scan it made no progress on)"
                .to_string(),
            Some("timeout") => "it did not start or stop within systemd's time limit".to_string(),
            Some("oom-kill") => "the kernel's out-of-memory killer ended it".to_string(),
            Some("start-limit-hit") => {
                "it failed too often in a short time, and systemd gave up restarting it".to_string()
            }
            Some("resources") => {
                "systemd could not set up what it needs to start (a folder, a credential, a \
                 user)"
                    .to_string()
            }
            Some(other) => format!(
                "systemd reports {other} ({} {status})",
                self.exit_code.as_deref().unwrap_or("?")
            ),
        }
    }
}

/// What the database says about the structures, for the email.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DbContext {
    /// Per structure: its name and its last accepted epoch's acquisition and processing time.
    pub last_epochs: Vec<(String, Option<String>, Option<String>)>,
    /// Files the dead run(s) had in hand: structure, path, when it began.
    pub in_hand: Vec<(String, String, String)>,
}

/// Reads [`DbContext`] from the database at `path`, read-only.
pub async fn db_context(path: &Path) -> Result<DbContext, String> {
    use sqlx::ConnectOptions as _;
    let mut conn = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(path)
        .read_only(true)
        .busy_timeout(Duration::from_secs(5))
        .connect()
        .await
        .map_err(|e| format!("cannot open {}: {e}", path.display()))?;
    let last_epochs: Vec<(String, Option<String>, Option<String>)> = sqlx::query_as(
        "SELECT s.name, MAX(e.acquired_at), MAX(e.processed_at) FROM structures s \
         LEFT JOIN epochs e ON e.structure_id = s.id AND e.status = 'accepted' \
         GROUP BY s.name ORDER BY s.name",
    )
    .fetch_all(&mut conn)
    .await
    .map_err(|e| format!("cannot read the epochs of {}: {e}", path.display()))?;
    let in_hand: Vec<(String, String, String)> = sqlx::query_as(
        "SELECT structure, file_path, started_at FROM file_attempts \
         WHERE failed_epoch_id IS NULL ORDER BY id",
    )
    .fetch_all(&mut conn)
    .await
    .map_err(|e| format!("cannot read the files in hand from {}: {e}", path.display()))?;
    Ok(DbContext {
        last_epochs,
        in_hand,
    })
}

/// This machine's name, for the subject.
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| std::fs::read_to_string("/etc/hostname"))
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "this server".to_string())
}

/// The configuration named on the command line could not be used: why, and the last good
/// one the email was sent with instead (see [`crate::last_good`]).
pub type ConfigProblem = (crate::config::ConfigError, LastGood);

/// The email's subject and plain-text body; `problem` when `cfg` is the last good
/// configuration because the configured one cannot be used.
pub fn down_text(
    host: &str,
    cfg: &Config,
    stopped: &Stopped,
    db: &Result<DbContext, String>,
    problem: Option<&ConfigProblem>,
    now: DateTime<Utc>,
) -> (String, String) {
    let names: Vec<&str> = cfg.structures.iter().map(|s| s.name.as_str()).collect();
    let subject = if stopped.given_up() || stopped.config_unusable() {
        format!("[SYSTEM] damwatch stopped on {host} and is not restarted: nothing is monitored")
    } else {
        format!("[SYSTEM] damwatch stopped on {host}: nothing is monitored until it runs again")
    };
    let mut body = format!(
        "The damwatch daemon ({}) on {host} stopped at about {}.\n\
         Cause: {}.\n\n\
         Until it runs again, no scan is processed and no alarm is sent for any structure: {}.\n\n",
        stopped.unit,
        now.format("%Y-%m-%d %H:%M UTC"),
        stopped.cause(),
        names.join(", "),
    );
    if let Some((error, lg)) = problem {
        body.push_str(&format!(
            "The configuration cannot be used: {error}\n\
             The daemon cannot start with it, so that is probably why it stopped: correct the \
             file (`damwatch check-config` says what is wrong) and start the daemon again. \
             This email went to the recipients of the configuration the daemon last started \
             with ({}, saved {}).\n\n",
            lg.file.display(),
            crate::store::readable_ts(&lg.saved_at),
        ));
    }
    if stopped.config_unusable() {
        body.push_str(
            "systemd does not restart it for this: it stays stopped until the file is corrected \
             and someone starts it.\n\n",
        );
    } else if stopped.given_up() {
        body.push_str(
            "systemd does not restart it any more: it stays stopped until someone starts it.\n\n",
        );
    } else {
        body.push_str(
            "systemd restarts it by itself (Restart=on-failure) unless it fails too often in a \
             short time; then it gives up, and another email like this one says so. Once a \
             start has kept running for a while ([daemon] stable_after, 2 minutes by default), \
             the daemon emails \"damwatch runs again\".\n\n",
        );
    }
    match db {
        Ok(ctx) => {
            if !ctx.in_hand.is_empty() {
                body.push_str("It was processing:\n");
                for (s, f, t) in &ctx.in_hand {
                    body.push_str(&format!(
                        "  {s}: {f} (since {})\n",
                        crate::store::readable_ts(t)
                    ));
                }
                body.push_str(
                    "A file on which damwatch stops twice is set aside at the next start (an \
                     \"epoch failed\" alert says so), so that the other scans are processed.\n\n",
                );
            }
            if !ctx.last_epochs.is_empty() {
                body.push_str("Last accepted scan per structure:\n");
                for (s, acquired, processed) in &ctx.last_epochs {
                    match (acquired, processed) {
                        (Some(a), Some(p)) => body.push_str(&format!(
                            "  {s}: acquired {}, processed {}\n",
                            crate::store::readable_ts(a),
                            crate::store::readable_ts(p)
                        )),
                        _ => body.push_str(&format!("  {s}: none yet\n")),
                    }
                }
                body.push('\n');
            }
        }
        Err(e) => body.push_str(&format!(
            "The database could not be read for this email: {e}. If that is why damwatch \
             stopped, see \"monitoring interrupted\" in the operator guide.\n\n"
        )),
    }
    let journal = match &stopped.invocation {
        Some(id) => format!("journalctl _SYSTEMD_INVOCATION_ID={id}"),
        None => format!("journalctl -u {} -n 200", stopped.unit),
    };
    body.push_str(&format!(
        "What to do (on {host}):\n\
         1. `systemctl status {unit}` and `{journal}`: the last lines say why.\n\
         2. Fix the cause (the operator guide lists the usual ones), then\n   \
         `systemctl reset-failed {unit}; systemctl start {unit}`.\n\
         3. `damwatch status` shows that scans are processed again.\n\n\
         This email is sent by damwatch-down.service (OnFailure= of {unit}), directly and not \
         through the database, when the daemon fails.\n",
        unit = stopped.unit,
    ));
    (subject, body)
}

/// The email to `to` from `from`, dated `now`.
pub fn down_message(
    from: &Mailbox,
    to: &[Mailbox],
    subject: &str,
    body: &str,
    now: DateTime<Utc>,
) -> anyhow::Result<Message> {
    crate::daemon::interrupted::direct_message(
        from,
        to,
        subject.to_string(),
        "down",
        body.to_string(),
        now.into(),
    )
    .map_err(|e| anyhow::anyhow!("notify-down: cannot build the message: {e}"))
}

/// Builds and sends (or with `--print`, prints) the email; returns what to print.
pub async fn notify_down(
    cfg: &Config,
    args: &NotifyDownArgs,
    problem: Option<&ConfigProblem>,
    now: DateTime<Utc>,
) -> anyhow::Result<String> {
    let stopped = Stopped::from_env(args.unit.as_deref());
    let db = match tokio::time::timeout(DB_LIMIT, db_context(&cfg.store.path)).await {
        Ok(r) => r,
        Err(_) => Err(format!(
            "{} did not answer within {} s",
            cfg.store.path.display(),
            DB_LIMIT.as_secs()
        )),
    };
    let Some(smtp) = &cfg.smtp else {
        anyhow::bail!(
            "{} has no [smtp] section: nobody can be told that damwatch stopped ({})",
            cfg.source.display(),
            stopped.cause()
        );
    };
    let to = cfg.all_recipients();
    if to.is_empty() {
        anyhow::bail!(
            "no structure in {} has recipients: nobody can be told that damwatch stopped",
            cfg.source.display()
        );
    }
    let (subject, body) = down_text(&host_name(), cfg, &stopped, &db, problem, now);
    let names: Vec<String> = to.iter().map(|m| m.email.to_string()).collect();
    if args.print {
        return Ok(format!(
            "To: {}\nSubject: {subject}\n\n{body}",
            names.join(", ")
        ));
    }
    let message = down_message(&smtp.from, &to, &subject, &body, now)?;
    let mailer = Mailer::new(smtp).map_err(|e| anyhow::anyhow!("the email was not sent: {e}"))?;
    match mailer.send(&message).await {
        Ok(reply) => Ok(format!(
            "emailed {} that {} stopped; cause: {}; the server said: {} {}",
            names.join(", "),
            stopped.unit,
            stopped.cause(),
            reply.code,
            reply.text
        )),
        Err(e) => Err(anyhow::anyhow!(
            "the email that {} stopped was not sent to {}: {e}",
            stopped.unit,
            names.join(", ")
        )),
    }
}

/// Runs `damwatch notify-down`: with the configuration at `config`, or, when that cannot be
/// used, with the one the daemon last started with ([`crate::last_good`]).
pub fn run_notify_down(config: &Path, args: &NotifyDownArgs) -> anyhow::Result<()> {
    let (cfg, problem) = crate::last_good::config_or_last_good(config)
        .map_err(|e| anyhow::anyhow!("{e}: nobody can be told that damwatch stopped"))?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let text = rt.block_on(notify_down(&cfg, args, problem.as_ref(), Utc::now()))?;
    crate::print_out(&format!("{text}\n"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_result_systemd_names_is_said_in_words() {
        let s = |r: &str, status: &str| Stopped {
            unit: "damwatch.service".into(),
            result: Some(r.into()),
            exit_code: Some("killed".into()),
            exit_status: Some(status.into()),
            invocation: None,
        };
        assert!(s("watchdog", "ABRT").cause().contains("watchdog"));
        assert!(s("exit-code", "1").cause().contains("status 1"));
        assert!(s("signal", "KILL").cause().contains("KILL"));
        assert!(s("oom-kill", "KILL").cause().contains("out-of-memory"));
        assert!(s("start-limit-hit", "").given_up());
        assert!(!s("watchdog", "ABRT").given_up());
        assert!(s("something-new", "9").cause().contains("something-new"));
        assert!(Stopped::default().cause().contains("unknown"));
    }
}
