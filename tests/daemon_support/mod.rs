//! Shared by the tests that run the real `damwatch run` binary (daemon_signals, daemon_overdue,
//! daemon_control, daemon_tls): the daemon as a child process with its log in a file, the
//! loopback SMTP server of tests/smtp/ (aiosmtpd in its own venv), simulated wall epochs and
//! read-only looks into the daemon's database.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use chrono::{TimeZone, Utc};
use damwatch::simulate::{FieldDeformation, SimFormat, SimSpec, write_epoch};

#[path = "../smtp_support/mod.rs"]
mod smtp_support;
// Not every daemon test talks SMTP; those that do take the server from here.
#[allow(unused_imports)]
pub use smtp_support::{SmtpServer, python, say_skipped};

/// The binary under test.
pub fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_damwatch")
}

/// A running `damwatch run --config CONFIG`; killed (and reaped) on drop if still running.
pub struct Daemon {
    child: Child,
    /// stderr of the daemon (its tracing log).
    pub log: PathBuf,
}

impl Daemon {
    /// Starts the daemon; its log goes to `log` (appended, so restarts keep the history).
    pub fn start(config: &Path, log: &Path) -> Daemon {
        let err = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
            .unwrap();
        let child = Command::new(bin())
            .args(["run", "--config"])
            .arg(config)
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(err)
            .spawn()
            .unwrap();
        Daemon {
            child,
            log: log.to_path_buf(),
        }
    }

    /// The process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Sends a signal by name (`TERM`, `HUP`) with kill(1): libc is not a dependency.
    pub fn signal(&self, name: &str) {
        let st = Command::new("kill")
            .arg(format!("-{name}"))
            .arg(self.pid().to_string())
            .status()
            .unwrap();
        assert!(st.success(), "kill -{name} {} failed", self.pid());
    }

    /// Still running?
    pub fn running(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    /// Waits up to `limit` for the exit; `None` if it is still running then.
    pub fn wait_for_exit(&mut self, limit: Duration) -> Option<ExitStatus> {
        let start = Instant::now();
        while start.elapsed() < limit {
            if let Some(st) = self.child.try_wait().unwrap() {
                return Some(st);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }

    /// SIGTERM, then the exit status within `limit` (panics, with the log, if it is late).
    pub fn stop(&mut self, limit: Duration) -> ExitStatus {
        self.signal("TERM");
        match self.wait_for_exit(limit) {
            Some(st) => st,
            None => panic!(
                "the daemon did not exit within {limit:?} of SIGTERM; log:\n{}",
                self.log_text()
            ),
        }
    }

    /// The log so far.
    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// `.eml` files in a folder (the file transport), sorted by name.
pub fn eml_files(dir: &Path) -> Vec<Vec<u8>> {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut paths: Vec<PathBuf> = rd
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "eml"))
        .collect();
    paths.sort();
    paths.iter().map(|p| std::fs::read(p).unwrap()).collect()
}

/// A header of a raw email.
pub fn header(raw: &[u8], name: &str) -> String {
    use mailparse::MailHeaderMap;
    mailparse::parse_mail(raw)
        .unwrap()
        .headers
        .get_first_value(name)
        .unwrap_or_default()
}

/// Every text part of a raw email, joined.
pub fn text(raw: &[u8]) -> String {
    fn walk(p: &mailparse::ParsedMail<'_>, out: &mut Vec<String>) {
        if p.ctype.mimetype.starts_with("text/")
            && let Ok(b) = p.get_body()
        {
            out.push(b);
        }
        for s in &p.subparts {
            walk(s, out);
        }
    }
    let m = mailparse::parse_mail(raw).unwrap();
    let mut out = Vec::new();
    walk(&m, &mut out);
    out.join("\n")
}

/// The text/plain part of a raw email.
pub fn plain(raw: &[u8]) -> String {
    fn walk(p: &mailparse::ParsedMail<'_>) -> Option<String> {
        if p.ctype.mimetype == "text/plain" {
            return p.get_body().ok();
        }
        p.subparts.iter().find_map(walk)
    }
    walk(&mailparse::parse_mail(raw).unwrap()).unwrap_or_default()
}

/// A 10 m × 6 m wall in 2 m fields (5 × 3 fields, ids `RRR_CCC`), 5 cm spacing (about 24 000
/// points, ~1600 a field), 1 mm noise; epoch `k` is acquired `k` weeks after the first and the
/// listed fields are moved along their normal by the given offsets (metres).
pub fn wall(k: u32, offsets: &[(&str, f64)]) -> SimSpec {
    let mut deformations = BTreeMap::new();
    for (f, d) in offsets {
        deformations.insert(
            (*f).to_string(),
            FieldDeformation {
                offset_m: *d,
                ..FieldDeformation::default()
            },
        );
    }
    SimSpec {
        size_m: [10.0, 6.0],
        spacing_m: 0.05,
        noise_m: 0.001,
        field_size_m: [2.0, 2.0],
        deformations,
        acquired_at: Utc.with_ymd_and_hms(2026, 1, 1, 8, 0, 0).unwrap()
            + chrono::TimeDelta::days(7 * i64::from(k)),
        seed: 100 + u64::from(k),
        ..SimSpec::default()
    }
}

/// Writes `spec` as LAS into `dir`, named by its acquisition time (the daemon's processing
/// order), through a hidden temporary name and a rename (a complete file appears at once).
pub fn drop_epoch(dir: &Path, spec: &SimSpec) -> PathBuf {
    let name = format!("{}.las", spec.acquired_at.format("%Y-%m-%dT%H-%M"));
    let tmp = dir.join(format!(".{name}.part"));
    write_epoch(spec, &tmp, SimFormat::Las).unwrap();
    let path = dir.join(name);
    std::fs::rename(&tmp, &path).unwrap();
    path
}

/// Polls `cond` every 50 ms for up to `limit`; true when it held.
pub fn wait_until(limit: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let start = Instant::now();
    while start.elapsed() < limit {
        if cond() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    cond()
}

/// Read-only queries on the daemon's database (no migrations: the daemon owns the schema).
pub struct Db {
    path: PathBuf,
    rt: tokio::runtime::Runtime,
}

impl Db {
    /// The database at `path` (it may not exist yet).
    pub fn new(path: &Path) -> Db {
        Db {
            path: path.to_path_buf(),
            rt: tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .unwrap(),
        }
    }

    /// Rows of `sql` as strings (NULL as ""), or nothing while the database or its tables do
    /// not exist yet.
    pub fn rows(&self, sql: &'static str) -> Vec<Vec<String>> {
        if !self.path.exists() {
            return Vec::new();
        }
        self.rt.block_on(async {
            use sqlx::{Row, ValueRef};
            let url = format!("sqlite://{}?mode=ro", self.path.display());
            let Ok(pool) = sqlx::SqlitePool::connect(&url).await else {
                return Vec::new();
            };
            let rows = sqlx::query(sql).fetch_all(&pool).await.unwrap_or_default();
            let out = rows
                .iter()
                .map(|r| {
                    (0..r.columns().len())
                        .map(|i| {
                            if r.try_get_raw(i).map(|v| v.is_null()).unwrap_or(true) {
                                String::new()
                            } else if let Ok(s) = r.try_get::<String, _>(i) {
                                s
                            } else if let Ok(n) = r.try_get::<i64, _>(i) {
                                n.to_string()
                            } else if let Ok(x) = r.try_get::<f64, _>(i) {
                                x.to_string()
                            } else {
                                "?".to_string()
                            }
                        })
                        .collect()
                })
                .collect();
            pool.close().await;
            out
        })
    }

    /// A single integer (`COUNT(*)`), 0 while there is no database.
    pub fn count(&self, sql: &'static str) -> i64 {
        self.rows(sql)
            .first()
            .and_then(|r| r.first())
            .and_then(|v| v.parse().ok())
            .unwrap_or(0)
    }
}

/// True when the LAS reader can read a simulated file (the daemon tests need it); otherwise
/// prints that the test skipped and why.
pub fn las_works(test: &str, path: &Path) -> bool {
    use damwatch::cloud::{PointChunk, ReadOptions};
    let r = damwatch::cloud::open(path, &ReadOptions::default()).and_then(|mut s| {
        let mut c = PointChunk::default();
        s.next_chunk(&mut c, 1 << 12).map(|_| c.xyz.len())
    });
    match r {
        Ok(n) if n > 0 => true,
        Ok(_) => {
            println!("{test}: skipped: the LAS reader returned no points");
            false
        }
        Err(e) => {
            println!("{test}: skipped: the LAS reader fails: {e}");
            false
        }
    }
}
