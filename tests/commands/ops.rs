#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The operators' commands as the real binary against a real SQLite file: `alerts list`, `ack`,
//! `silence`, `unsilence`, `status`, `test-email`, and the examples in every `--help`.
//!
//! The alert states come from the daemon's own epoch pipeline ([`Pipeline::process`]) on
//! scans written by `damwatch simulate`: a 6 m × 4 m wall, 2 m fields (3 columns × 2 rows),
//! with three fields moved 5 cm along their normal. The pipeline is run directly (not the
//! daemon's loop) so the test decides when each epoch is evaluated; its `now` is the real clock,
//! so reminders (`repeat_every = "1s"`) are made due by sleeping just over a second.

use crate::cli_support;
use crate::smtp_support;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::Arc;
use std::time::Duration;

use cli_support::{commands_in_help, damwatch, ok, stderr, stdout};
use damwatch::config::Config;
use damwatch::daemon::pipeline::{FileOutcome, Pipeline};
use damwatch::store::Store;
use serde_json::Value;
use smtp_support::SmtpServer;

fn fails(o: Output) -> String {
    assert!(!o.status.success(), "unexpected success: {}", stdout(&o));
    stderr(&o)
}

fn json(o: Output) -> Value {
    serde_json::from_str(&ok(o)).unwrap()
}

/// Writes one simulated epoch of the 6 m × 4 m wall, acquired on day `day` of January 2026 (the
/// LAS file carries the time); `moved` fields are offset by 5 cm.
fn simulate(out: &Path, day: u32, seed: u64, moved: &[&str]) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_damwatch"));
    cmd.args(["simulate", "--size", "6x4", "--spacing", "0.04", "--seed"])
        .arg(seed.to_string())
        .arg(format!("--acquired-at=2026-01-{day:02}T08:00:00Z"))
        .arg("--out")
        .arg(out);
    for f in moved {
        cmd.arg(format!("--offset={f}:0.05"));
    }
    let o = cmd.output().unwrap();
    assert!(o.status.success(), "simulate: {}", stderr(&o));
}

const MOVED: [&str; 3] = ["000_000", "000_002", "001_001"];

struct Site {
    dir: tempfile::TempDir,
    config_path: PathBuf,
    config: Config,
    store: Store,
}

impl Site {
    async fn new() -> Site {
        let dir = tempfile::tempdir().unwrap();
        let toml = r#"
version = 1
[store]
path = "damwatch.db"
[smtp]
transport = "file"
outbox_dir = "outbox"
from = "damwatch <damwatch@dam.example.org>"
[[structure]]
name = "wall"
surface = "concrete"
field_size = 2.0
expect_every = "1d"
  [structure.recipients]
  warning = ["eng@dam.example.org"]
  [[structure.rule]]
  metric = "change_n"
  level = "warning"
  above = 0.02
  repeat_every = "1s"
[[structure]]
name = "slope"
surface = "concrete"
field_size = 2.0
expect_every = "1d"
[[structure]]
name = "empty"
surface = "concrete"
field_size = 2.0
"#;
        let config_path = dir.path().join("damwatch.toml");
        std::fs::write(&config_path, toml).unwrap();
        let config = Config::load(&config_path).unwrap();
        let store = Store::open(&config.store.path).await.unwrap();
        Site {
            dir,
            config_path,
            config,
            store,
        }
    }

    fn pipeline(&self, structure: &str) -> Pipeline {
        Pipeline {
            store: self.store.clone(),
            structure: Arc::new(self.config.structure(structure).unwrap().clone()),
            smtp: self.config.smtp.clone().map(Arc::new),
            on_done: damwatch::config::OnDone::Keep,
            disk: None,
            checked_reference: Default::default(),
            read_failures: Default::default(),
            backup_every: None,
            drop_watch: None,
        }
    }

    /// Simulates and processes one epoch of `structure`, acquired on day `day` of 2026-01.
    async fn epoch(&self, structure: &str, day: u32, seed: u64, moved: &[&str]) -> i64 {
        let path = self.dir.path().join(format!("{structure}-{day:02}.las"));
        simulate(&path, day, seed, moved);
        match self.pipeline(structure).process(&path).await.unwrap() {
            FileOutcome::Accepted { epoch_id, .. } => epoch_id,
            other => panic!("{other:?}"),
        }
    }

    fn run(&self, args: &[&str]) -> Output {
        damwatch(&self.config_path, args)
    }

    /// The transitions an epoch caused: (field, kind, notify, silenced_by).
    async fn transitions(&self, epoch_id: i64) -> Vec<(Option<String>, String, bool, Value)> {
        let rows: Vec<(String, bool)> = sqlx::query_as(
            "SELECT transition_json, notify FROM alert_transitions WHERE epoch_id = ? ORDER BY id",
        )
        .bind(epoch_id)
        .fetch_all(self.store.pool())
        .await
        .unwrap();
        rows.iter()
            .map(|(j, n)| {
                let t: Value = serde_json::from_str(j).unwrap();
                (
                    t["field"].as_str().map(str::to_string),
                    t["kind"].as_str().unwrap().to_string(),
                    *n,
                    t["silenced_by"].clone(),
                )
            })
            .collect()
    }
}

fn alert_of<'a>(list: &'a Value, field: &str) -> &'a Value {
    list["alerts"]
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["field"] == field)
        .unwrap_or_else(|| panic!("no alert on {field}: {list:#}"))
}

/// The reminder period of the rule plus a margin for the clock's granularity.
const PAST_REPEAT: Duration = Duration::from_millis(1100);

#[tokio::test(flavor = "multi_thread")]
async fn list_ack_silence_unsilence_round_trip_and_the_daemon_honours_them() {
    let site = Site::new().await;
    let e1 = site.epoch("wall", 1, 1, &[]).await;
    let e2 = site.epoch("wall", 8, 2, &MOVED).await;
    assert_eq!((e1, e2), (1, 2));

    // Three fields over 2 cm: firing at once (persistence 1).
    let list = json(site.run(&["alerts", "list", "--format", "json"]));
    let alerts = list["alerts"].as_array().unwrap();
    assert_eq!(alerts.len(), 3, "{list:#}");
    for f in MOVED {
        let a = alert_of(&list, f);
        assert_eq!(
            (&a["structure"], &a["alert"], &a["phase"], &a["unit"]),
            (
                &"wall".into(),
                &"warning:change_n".into(),
                &"firing".into(),
                &"m".into()
            )
        );
        // A pure 5 cm shift of the field: change N = centroid distance (5 cm) + tilt × diagonal,
        // the tilt being noise only (3 mm noise over ~2 500 points per field fits the plane to
        // a few hundredths of a millimetre, ×2.8 m diagonal). 5 mm of slack covers that.
        let v = a["last_value"].as_f64().unwrap();
        assert!((v - 0.05).abs() < 0.005, "{f}: change N {v}");
        assert!(a["acknowledged"].is_null());
    }
    let table = ok(site.run(&["alerts", "list"]));
    assert!(table.starts_with("id  "), "{table}");
    assert!(
        table.contains("warning:change_n") && table.contains(" m "),
        "{table}"
    );
    assert!(table.contains("No silences in force."), "{table}");

    let ids: Vec<i64> = MOVED
        .iter()
        .map(|f| alert_of(&list, f)["id"].as_i64().unwrap())
        .collect();
    let (a, b) = (ids[0], ids[1]);

    // Acknowledge A; unknown ids are refused plainly.
    let said = ok(site.run(&[
        "alerts",
        "ack",
        &a.to_string(),
        "--by",
        "J. Nowak",
        "--note",
        "checked on site",
    ]));
    assert!(said.contains("acknowledged by J. Nowak"), "{said}");
    let err = fails(site.run(&["alerts", "ack", "999", "--by", "J. Nowak"]));
    assert!(err.contains("there is no alert 999"), "{err}");
    let list = json(site.run(&["alerts", "list", "--format", "json"]));
    let acked = &alert_of(&list, MOVED[0])["acknowledged"];
    assert_eq!(
        (&acked["by"], &acked["note"]),
        (&"J. Nowak".into(), &"checked on site".into())
    );
    assert_eq!(alert_of(&list, MOVED[0])["phase"], "firing");
    // The acknowledgement is a recorded, not notified, transition.
    let (kind, notify): (String, bool) = sqlx::query_as(
        "SELECT json_extract(transition_json, '$.kind'), notify FROM alert_transitions \
         WHERE epoch_id IS NULL ORDER BY id DESC LIMIT 1",
    )
    .fetch_one(site.store.pool())
    .await
    .unwrap();
    assert_eq!((kind.as_str(), notify), ("acknowledged", false));

    // Epoch 3, after the reminder period: A and C still moved, B back. C (not acknowledged) is
    // reminded, A (acknowledged) is not, B resolves.
    tokio::time::sleep(PAST_REPEAT).await;
    let e3 = site.epoch("wall", 15, 3, &[MOVED[0], MOVED[2]]).await;
    let t3 = site.transitions(e3).await;
    let of = |f: &str| -> Vec<String> {
        t3.iter()
            .filter(|t| t.0.as_deref() == Some(f))
            .map(|t| t.1.clone())
            .collect()
    };
    assert_eq!(of(MOVED[0]), Vec::<String>::new(), "{t3:?}");
    assert_eq!(of(MOVED[1]), ["resolved"], "{t3:?}");
    assert_eq!(of(MOVED[2]), ["reminder"], "{t3:?}");

    // B is resolved now: not listed by default, and not acknowledgeable.
    let list = json(site.run(&["alerts", "list", "--format", "json"]));
    assert_eq!(list["alerts"].as_array().unwrap().len(), 2, "{list:#}");
    let all = json(site.run(&["alerts", "list", "--all", "--format", "json"]));
    assert_eq!(alert_of(&all, MOVED[1])["phase"], "resolved");
    let err = fails(site.run(&["alerts", "ack", &b.to_string(), "--by", "J. Nowak"]));
    assert!(
        err.contains(&format!("alert {b}"))
            && err.contains("it is resolved, not firing or pending"),
        "{err}"
    );

    // Silence field B's change_n for two days.
    let said = ok(site.run(&[
        "alerts",
        "silence",
        "--structure",
        "wall",
        "--field",
        MOVED[1],
        "--metric",
        "change_n",
        "--for",
        "2d",
        "--by",
        "J. Nowak",
        "--reason",
        "scaffolding",
    ]));
    assert!(said.starts_with("silence 1: wall field 000_002"), "{said}");
    let list = json(site.run(&["alerts", "list", "--format", "json"]));
    let s = &list["silences"][0];
    assert_eq!(
        (
            &s["id"],
            &s["field"],
            &s["metric"],
            &s["status"],
            &s["created_by"]
        ),
        (
            &1.into(),
            &MOVED[1].into(),
            &"change_n".into(),
            &"active".into(),
            &"J. Nowak".into()
        )
    );
    // It ends two days after it started (both stored to the millisecond).
    let from = chrono::DateTime::parse_from_rfc3339(s["starts_at"].as_str().unwrap()).unwrap();
    let until = chrono::DateTime::parse_from_rfc3339(s["ends_at"].as_str().unwrap()).unwrap();
    assert_eq!(until - from, chrono::TimeDelta::days(2));
    let table = ok(site.run(&["alerts", "list"]));
    println!("{table}");
    assert!(
        table.contains("Silences:") && table.contains("scaffolding"),
        "{table}"
    );
    let mut conn = site.store.conn().await.unwrap();
    let active = damwatch::store::silences::active(&mut conn, "wall", chrono::Utc::now())
        .await
        .unwrap();
    drop(conn);
    assert_eq!(active.len(), 1);
    assert_eq!(active[0].field.as_deref(), Some(MOVED[1]));

    // The daemon applies it: B fires again, recorded but not notified, naming the silence; C
    // (not covered) is reminded as usual.
    tokio::time::sleep(PAST_REPEAT).await;
    let e4 = site.epoch("wall", 22, 4, &MOVED).await;
    let t4 = site.transitions(e4).await;
    assert_eq!(t4.len(), 2, "{t4:?}");
    assert_eq!(
        (t4[0].0.as_deref(), t4[0].1.as_str(), t4[0].2),
        (Some(MOVED[1]), "firing", false)
    );
    assert_eq!(t4[0].3, "J. Nowak: scaffolding");
    assert_eq!(
        (t4[1].0.as_deref(), t4[1].1.as_str(), t4[1].2),
        (Some(MOVED[2]), "reminder", true)
    );

    // Bad silences are refused with the reason.
    for (args, want) in [
        (
            vec!["--structure", "nope", "--for", "1d"],
            "no structure is named \"nope\"",
        ),
        (
            vec!["--structure", "wall", "--until", "2020-01-01T00:00:00Z"],
            "not in the future",
        ),
        (
            vec!["--structure", "wall", "--until", "tomorrow"],
            "not an RFC 3339 time",
        ),
        (vec!["--structure", "wall", "--for", "3x"], "--for"),
        (
            vec!["--structure", "wall", "--field", "009_009", "--for", "1d"],
            "has no field \"009_009\"",
        ),
        (
            vec!["--structure", "wall", "--metric", "speed", "--for", "1d"],
            "unknown metric",
        ),
        (vec!["--structure", "wall"], "--for"),
        (
            vec![
                "--structure",
                "wall",
                "--for",
                "1d",
                "--until",
                "2030-01-01T00:00:00Z",
            ],
            "cannot be used with",
        ),
    ] {
        let mut a = vec!["alerts", "silence"];
        a.extend(&args);
        a.extend(["--by", "x", "--reason", "y"]);
        let err = fails(site.run(&a));
        assert!(err.contains(want), "{args:?}: {err}");
    }

    // Unsilence: once; then it is ended, and unknown ids are refused.
    let said = ok(site.run(&["alerts", "unsilence", "1", "--by", "A. Engineer"]));
    assert!(
        said.contains("silence 1 (wall) ended by A. Engineer"),
        "{said}"
    );
    let err = fails(site.run(&["alerts", "unsilence", "1", "--by", "A. Engineer"]));
    assert!(err.contains("silence 1 is already ended"), "{err}");
    let err = fails(site.run(&["alerts", "unsilence", "77", "--by", "A. Engineer"]));
    assert!(err.contains("there is no silence 77"), "{err}");
    let list = json(site.run(&["alerts", "list", "--format", "json"]));
    assert_eq!(list["silences"].as_array().unwrap().len(), 0);
    let all = json(site.run(&["alerts", "list", "--all", "--format", "json"]));
    assert_eq!(
        (
            &all["silences"][0]["status"],
            &all["silences"][0]["ended_by"]
        ),
        (&"ended".into(), &"A. Engineer".into())
    );
    let mut conn = site.store.conn().await.unwrap();
    let active = damwatch::store::silences::active(&mut conn, "wall", chrono::Utc::now())
        .await
        .unwrap();
    assert!(active.is_empty(), "{active:?}");
    drop(conn);

    // Once no silence covers it, B's silenced firing is reminded (it was never told), and C's
    // reminder is due again.
    tokio::time::sleep(PAST_REPEAT).await;
    let e5 = site.epoch("wall", 29, 5, &MOVED).await;
    let t5 = site.transitions(e5).await;
    let got: Vec<(Option<&str>, &str, bool)> = t5
        .iter()
        .map(|t| (t.0.as_deref(), t.1.as_str(), t.2))
        .collect();
    assert_eq!(
        got,
        [
            (Some(MOVED[1]), "reminder", true),
            (Some(MOVED[2]), "reminder", true)
        ]
    );

    // --structure filters; an unknown one is an error.
    let none = json(site.run(&["alerts", "list", "--structure", "slope", "--format", "json"]));
    assert_eq!(none["alerts"].as_array().unwrap().len(), 0);
    let err = fails(site.run(&["alerts", "list", "--structure", "nope"]));
    assert!(err.contains("no structure is named \"nope\""), "{err}");
}

#[tokio::test(flavor = "multi_thread")]
async fn status_shows_last_epochs_overdue_alerts_outbox_and_failures() {
    let site = Site::new().await;
    site.epoch("wall", 1, 1, &[]).await;
    let e2 = site.epoch("wall", 8, 2, &MOVED).await;
    // The slope: a reference processed "three days ago" (expect_every 1d), then a broken file.
    site.epoch("slope", 1, 5, &[]).await;
    let three_days_ago = damwatch::store::ts(chrono::Utc::now() - chrono::TimeDelta::days(3));
    sqlx::query(
        "UPDATE epochs SET processed_at = ? WHERE structure_id = \
         (SELECT id FROM structures WHERE name = 'slope')",
    )
    .bind(&three_days_ago)
    .execute(site.store.pool())
    .await
    .unwrap();
    let bad = site.dir.path().join("slope-2026-01-05T08-00.las");
    std::fs::write(&bad, b"LASF but not really a LAS file").unwrap();
    let failed = site.pipeline("slope").process(&bad).await.unwrap();
    let FileOutcome::Failed {
        epoch_id: bad_id, ..
    } = failed
    else {
        panic!("{failed:?}")
    };
    // What the outbox holds (no notifier runs here, so every queued email is still pending).
    let (queued, oldest): (i64, String) = sqlx::query_as(
        "SELECT COUNT(*), MIN(o.created_at) FROM outbox o \
         JOIN structures s ON s.id = o.structure_id WHERE s.name = 'wall' AND o.status = 'pending'",
    )
    .fetch_one(site.store.pool())
    .await
    .unwrap();
    assert!(queued >= 1);

    let v = json(site.run(&["status", "--format", "json"]));
    let st = v["structures"].as_array().unwrap();
    assert_eq!(st.len(), 3, "{v:#}");
    let wall = &st[0];
    assert_eq!(wall["structure"], "wall");
    assert_eq!(wall["last_epoch"]["id"], e2);
    assert_eq!(wall["last_epoch"]["status"], "accepted");
    assert_eq!(
        wall["last_epoch"]["acquired_at"],
        "2026-01-08T08:00:00.000Z"
    );
    assert_eq!(wall["overdue"], false);
    assert_eq!((&wall["firing"], &wall["pending"]), (&3.into(), &0.into()));
    assert_eq!(wall["outbox_pending"], queued);
    assert_eq!(wall["outbox_failed"], 0);
    assert_eq!(wall["oldest_pending_email_at"], oldest.as_str());

    let slope = &st[1];
    assert_eq!(slope["last_epoch"]["id"], bad_id);
    // An unreadable file is stored as a failed epoch (and its file moved to quarantine/).
    assert_eq!(slope["last_epoch"]["status"], "failed");
    assert_eq!(slope["overdue"], true);
    // Processed 3 days ago, expected every day: 2 days late, to within the seconds the test
    // took between setting the time and asking.
    let late = slope["overdue_by_s"].as_i64().unwrap();
    assert!((late - 2 * 86_400).abs() < 120, "{late}");
    assert_eq!(slope["last_epoch_error"]["epoch_id"], bad_id);
    assert!(
        !slope["last_epoch_error"]["error"]
            .as_str()
            .unwrap()
            .is_empty(),
        "{slope:#}"
    );
    let empty = &st[2];
    assert!(empty["last_epoch"].is_null());
    assert_eq!(empty["overdue"], false);

    let table = ok(site.run(&["status"]));
    println!("{table}");
    for want in [
        "wall\n",
        "3 firing (0 acknowledged), 0 pending",
        &format!("{queued} pending (oldest "),
        "every 1d: OVERDUE by 2d",
        &format!("last failure  epoch {bad_id} failed"),
        "empty\n  last epoch    none yet",
    ] {
        assert!(table.contains(want), "{want:?} not in:\n{table}");
    }
}

#[test]
fn every_command_has_examples_in_its_help() {
    let help = |args: &[&str]| -> String {
        let o = Command::new(env!("CARGO_BIN_EXE_damwatch"))
            .args(args)
            .arg("--help")
            .output()
            .unwrap();
        assert!(o.status.success(), "{args:?}: {}", stderr(&o));
        stdout(&o)
    };
    let top = help(&[]);
    assert!(top.contains("Examples:"), "{top}");
    // Every command the top-level help lists, so a new command without examples fails here.
    let commands = commands_in_help(&top);
    for want in [
        "alerts",
        "status",
        "test-email",
        "simulate",
        "demo",
        "print-config",
    ] {
        assert!(
            commands.iter().any(|c| c == want),
            "{want} not in {commands:?}"
        );
    }
    for c in &commands {
        let h = help(&[c]);
        assert!(
            h.contains("Examples:"),
            "damwatch {c} --help has no examples:\n{h}"
        );
    }
    for sub in ["list", "ack", "silence", "unsilence"] {
        let h = help(&["alerts", sub]);
        assert!(
            h.contains("Examples:\n  damwatch alerts "),
            "alerts {sub}:\n{h}"
        );
    }
}

// ---- test-email against the loopback SMTP server of tests/smtp/ ----

fn smtp_config(dir: &Path, smtp: &str) -> PathBuf {
    let path = dir.join("damwatch.toml");
    std::fs::write(
        &path,
        format!(
            "version = 1\n[store]\npath = \"damwatch.db\"\n[smtp]\nfrom = \"damwatch <damwatch@dam.example.org>\"\ntimeout = \"5s\"\n{smtp}\n\
             [[structure]]\nname = \"wall\"\nsurface = \"concrete\"\nfield_size = 2.0\n  [structure.recipients]\n  warning = [\"eng@dam.example.org\"]\n  alarm = [\"eng@dam.example.org\", \"safety@dam.example.org\"]\n"
        ),
    )
    .unwrap();
    path
}

#[test]
fn test_email_prints_the_servers_reply_and_sends_to_every_recipient() {
    let Some(server) = SmtpServer::start("test_email", "plain", None) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let cfg = smtp_config(
        dir.path(),
        &format!(
            "host = \"127.0.0.1\"\nport = {}\ntls = \"none\"",
            server.port
        ),
    );
    let said = ok(damwatch(
        &cfg,
        &["test-email", "--to", "ops@dam.example.org"],
    ));
    // The server's reply as server.py words it.
    assert!(
        said.contains("the server said: 250 2.0.0 Ok: queued as DW0001"),
        "{said}"
    );
    assert_eq!(
        server.message(1).1["rcpt_tos"],
        serde_json::json!(["ops@dam.example.org"])
    );
    // Without --to: every configured address, once.
    let said = ok(damwatch(&cfg, &["test-email"]));
    assert!(said.contains("queued as DW0002"), "{said}");
    assert_eq!(
        server.message(2).1["rcpt_tos"],
        serde_json::json!(["eng@dam.example.org", "safety@dam.example.org"])
    );
    let err = fails(damwatch(&cfg, &["test-email", "--to", "not an address"]));
    assert!(err.contains("--to \"not an address\""), "{err}");
}

#[test]
fn test_email_with_a_wrong_password_says_to_check_the_user_and_password() {
    let Some(server) = SmtpServer::start("test_email_auth", "starttls", Some("damwatch:right-one"))
    else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let pw = dir.path().join("smtp-password");
    std::fs::write(&pw, "wrong-one\n").unwrap();
    let ca = server.path("ca.pem");
    let cfg = smtp_config(
        dir.path(),
        &format!(
            "host = \"127.0.0.1\"\nport = {}\ntls = \"starttls\"\nca_file = {:?}\nusername = \"damwatch\"\npassword_file = {:?}",
            server.port,
            ca.display().to_string(),
            pw.display().to_string()
        ),
    );
    let err = fails(damwatch(
        &cfg,
        &["test-email", "--to", "ops@dam.example.org"],
    ));
    // The server's code and text, then one line of advice naming the keys.
    assert!(err.contains("at auth") && err.contains("535"), "{err}");
    assert!(err.contains("Authentication credentials invalid"), "{err}");
    println!("{err}");
    let advice = err.lines().find(|l| l.starts_with("what to do:")).unwrap();
    assert!(
        advice.contains("smtp.username (\"damwatch\")") && advice.contains("smtp.password_file"),
        "{advice}"
    );
    assert!(!err.contains("wrong-one"), "the password was shown: {err}");

    // The right password: accepted.
    std::fs::write(&pw, "right-one\n").unwrap();
    let said = ok(damwatch(
        &cfg,
        &["test-email", "--to", "ops@dam.example.org"],
    ));
    assert!(said.contains("the server said: 250 "), "{said}");
}

#[test]
fn test_email_without_a_server_or_without_smtp_says_what_to_do() {
    let dir = tempfile::tempdir().unwrap();
    // A port that was just free: connection refused.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let cfg = smtp_config(
        dir.path(),
        &format!("host = \"127.0.0.1\"\nport = {port}\ntls = \"none\""),
    );
    let err = fails(damwatch(
        &cfg,
        &["test-email", "--to", "ops@dam.example.org"],
    ));
    assert!(err.contains("at connect"), "{err}");
    let advice = err.lines().find(|l| l.starts_with("what to do:")).unwrap();
    assert!(advice.contains("smtp.host and smtp.port"), "{advice}");

    let missing = smtp_config(
        dir.path(),
        "host = \"127.0.0.1\"\nusername = \"dw\"\npassword_file = \"no-such-file\"",
    );
    let err = fails(damwatch(
        &missing,
        &["test-email", "--to", "ops@dam.example.org"],
    ));
    assert!(
        err.contains("no-such-file") && err.contains("what to do: check smtp.password_file"),
        "{err}"
    );

    let cfg = dir.path().join("nosmtp.toml");
    std::fs::write(&cfg, "version = 1\n[store]\npath = \"x.db\"\n").unwrap();
    let err = fails(damwatch(&cfg, &["test-email"]));
    assert!(err.contains("has no [smtp] section"), "{err}");
}

/// Splits a shell command line: whitespace separates, double quotes group, `#` starts a comment.
fn shell_words(line: &str) -> Vec<String> {
    let mut words = Vec::new();
    let mut cur = String::new();
    let (mut quoted, mut any) = (false, false);
    for ch in line.chars() {
        match ch {
            '"' => {
                quoted = !quoted;
                any = true;
            }
            '#' if !quoted => break,
            c if c.is_whitespace() && !quoted => {
                if any {
                    words.push(std::mem::take(&mut cur));
                    any = false;
                }
            }
            c => {
                cur.push(c);
                any = true;
            }
        }
    }
    if any {
        words.push(cur);
    }
    words
}

#[test]
fn every_command_in_the_operator_guide_parses() {
    let guide =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/operator.md"))
            .unwrap();
    // Continuation lines joined, as the shell would.
    let joined = guide.replace("\\\n", " ");
    let dir = tempfile::tempdir().unwrap();
    // No database and no [smtp]: every command stops after parsing, with a runtime error (exit
    // status 1) or success; clap's usage errors exit with 2.
    let cfg = dir.path().join("damwatch.toml");
    std::fs::write(&cfg, "version = 1\n[store]\npath = \"none.db\"\n").unwrap();
    let mut seen = Vec::new();
    for line in joined.lines().map(str::trim) {
        let Some(cmd) = line.strip_prefix("sudo -u damwatch damwatch ") else {
            continue;
        };
        let args: Vec<String> = shell_words(cmd)
            .into_iter()
            .map(|w| if w == "ID" { "1".to_string() } else { w })
            .collect();
        let o = damwatch(&cfg, &args.iter().map(String::as_str).collect::<Vec<_>>());
        assert_ne!(o.status.code(), Some(2), "{line}: {}", stderr(&o));
        assert!(!stderr(&o).contains("Usage:"), "{line}: {}", stderr(&o));
        seen.push(args[0].clone() + " " + args.get(1).map_or("", String::as_str));
    }
    for want in [
        "alerts list",
        "alerts ack",
        "alerts silence",
        "alerts unsilence",
        "status ",
        "test-email ",
    ] {
        assert!(
            seen.iter().any(|s| s.starts_with(want)),
            "{want:?} not in {seen:?}"
        );
    }
}
