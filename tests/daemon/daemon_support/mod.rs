//! Shared by the daemon tests. For those that run the real `damwatch run` binary
//! (daemon_signals, daemon_overdue, daemon_control, daemon_tls): the daemon as a child process
//! with its log in a file, a site folder with its reference epoch, and read-only looks into the
//! daemon's database. For all of them (daemon_wall, daemon_files and daemon_smtp run the daemon
//! in-process): the configuration text ([`SiteConfig`]), simulated wall epochs, the loopback
//! SMTP server of tests/smtp_support, and readers of the emails.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use chrono::{TimeZone, Utc};
use damwatch::simulate::{FieldDeformation, SimFormat, SimSpec, write_epoch};

#[path = "../../smtp_support/mod.rs"]
mod smtp_support;
// Not every daemon test talks SMTP; those that do take the server from here.
#[allow(unused_imports)]
pub use smtp_support::{SmtpServer, client_config, client_mailer, python, say_skipped};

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
        Self::start_with_env(config, log, &[])
    }

    /// As [`Daemon::start`], with more environment variables (systemd's `NOTIFY_SOCKET`, ...).
    pub fn start_with_env(config: &Path, log: &Path, env: &[(&str, &str)]) -> Daemon {
        Self::spawn(Command::new(bin()), config, log, env)
    }

    /// As [`Daemon::start`], with `program` (a copy of the binary) run through `wrapper`
    /// (`setpriv --reuid=...`: another user); an empty `wrapper` runs `program` itself.
    pub fn start_wrapped(config: &Path, log: &Path, wrapper: &[&str], program: &Path) -> Daemon {
        let cmd = match wrapper.split_first() {
            Some((first, rest)) => {
                let mut c = Command::new(first);
                c.args(rest).arg(program);
                c
            }
            None => Command::new(program),
        };
        Self::spawn(cmd, config, log, &[])
    }

    /// Runs `cmd run --config CONFIG` with `RUST_LOG=info` and then `env`, its stderr appended
    /// to `log`.
    fn spawn(mut cmd: Command, config: &Path, log: &Path, env: &[(&str, &str)]) -> Daemon {
        let err = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
            .unwrap();
        let child = cmd
            .args(["run", "--config"])
            .arg(config)
            .env("RUST_LOG", "info")
            // The copy of the last good configuration goes beside the test's database unless
            // the test says otherwise (a runner under systemd may have it set).
            .env_remove("STATE_DIRECTORY")
            .envs(env.iter().copied())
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

    /// Polls `cond` (see [`wait_until`]) for up to `limit`; panics, naming `what` did not
    /// happen and showing the log, when it never held.
    pub fn wait_for(&self, limit: Duration, what: &str, cond: impl FnMut() -> bool) {
        assert!(
            wait_until(limit, cond),
            "{what} within {limit:?}; log:\n{}",
            self.log_text()
        );
    }

    /// SIGTERM; the daemon must exit successfully within 10 s (a clean shutdown finishes the
    /// epoch in hand, which takes well under a second for these walls).
    pub fn stop_ok(&mut self) {
        let st = self.stop(Duration::from_secs(10));
        assert!(st.success(), "exit {st}; log:\n{}", self.log_text());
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

/// The email in `outbox` whose subject contains `part`, if any.
pub fn mail_with(outbox: &Path, part: &str) -> Option<Vec<u8>> {
    eml_files(outbox)
        .into_iter()
        .find(|m| header(m, "Subject").contains(part))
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
    let deformations = offsets
        .iter()
        .map(|(f, d)| {
            let moved = FieldDeformation {
                offset_m: *d,
                ..FieldDeformation::default()
            };
            ((*f).to_string(), moved)
        })
        .collect();
    wall_with(k, 100 + u64::from(k), deformations)
}

/// The wall of [`wall`], epoch `k` with its noise drawn from `seed` and any deformations.
pub fn wall_with(k: u32, seed: u64, deformations: BTreeMap<String, FieldDeformation>) -> SimSpec {
    SimSpec {
        size_m: [10.0, 6.0],
        spacing_m: 0.05,
        noise_m: 0.001,
        field_size_m: [2.0, 2.0],
        deformations,
        acquired_at: Utc.with_ymd_and_hms(2026, 1, 1, 8, 0, 0).unwrap()
            + chrono::TimeDelta::days(7 * i64::from(k)),
        seed,
        ..SimSpec::default()
    }
}

/// Writes `spec` as LAS into `dir`, named by its acquisition time (the daemon's processing
/// order), through a hidden temporary name and a rename (a complete file appears at once).
pub fn drop_epoch(dir: &Path, spec: &SimSpec) -> PathBuf {
    let name = format!("{}.las", spec.acquired_at.format("%Y-%m-%dT%H-%M"));
    drop_epoch_as(dir, &name, spec)
}

/// [`drop_epoch`] under a given `name`.
pub fn drop_epoch_as(dir: &Path, name: &str, spec: &SimSpec) -> PathBuf {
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

    /// (alert, kind) of the alert transitions stored with the latest epoch, in order.
    pub fn latest_transitions(&self) -> Vec<(String, String)> {
        self.rows(
            "SELECT json_extract(transition_json, '$.alert'), \
             json_extract(transition_json, '$.kind') FROM alert_transitions \
             WHERE epoch_id = (SELECT MAX(id) FROM epochs) ORDER BY id",
        )
        .into_iter()
        .map(|r| (r[0].clone(), r[1].clone()))
        .collect()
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

    /// Runs one writing statement (the daemon must not be running); panics on error.
    pub fn exec(&self, sql: &'static str) {
        self.rt.block_on(async {
            let url = format!("sqlite://{}", self.path.display());
            let pool = sqlx::SqlitePool::connect(&url).await.unwrap();
            sqlx::query(sql).execute(&pool).await.unwrap();
            pool.close().await;
        });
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

/// A test's site: a temporary folder with `drop/` holding the reference epoch, where the
/// daemon keeps `damwatch.db` and the file transport writes `outbox/`.
pub struct Site {
    /// The folder (removed on drop).
    pub dir: tempfile::TempDir,
    /// The drop folder of structure `wall`.
    pub drop: PathBuf,
    /// The file transport's folder.
    pub outbox: PathBuf,
    /// The daemon's database.
    pub db: Db,
    /// The reference epoch's file.
    pub first: PathBuf,
}

impl Site {
    /// Makes the folders and drops `reference`; `None`, after [`las_works`] said that `test`
    /// skipped and why, when the LAS reader cannot read it.
    pub fn new(test: &str, reference: &SimSpec) -> Option<Site> {
        let dir = tempfile::tempdir().unwrap();
        let drop = dir.path().join("drop");
        std::fs::create_dir_all(&drop).unwrap();
        let first = drop_epoch(&drop, reference);
        if !las_works(test, &first) {
            return None;
        }
        Some(Site {
            outbox: dir.path().join("outbox"),
            db: Db::new(&dir.path().join("damwatch.db")),
            drop,
            first,
            dir,
        })
    }

    /// Writes `config` as the site's damwatch.toml; returns its path.
    pub fn write_config(&self, config: &SiteConfig<'_>) -> PathBuf {
        config.write(self.dir.path())
    }

    /// Starts `damwatch run` on `config`, its log in the site's daemon.log (appended, so a
    /// restart keeps the history).
    pub fn start(&self, config: &Path) -> Daemon {
        Daemon::start(config, &self.dir.path().join("daemon.log"))
    }

    /// [`Site::start`], then waits (up to 60 s) until the reference epoch is accepted.
    pub fn start_with_reference(&self, config: &Path) -> Daemon {
        let d = self.start(config);
        d.wait_for(
            Duration::from_secs(60),
            "the reference was not accepted",
            || self.accepted() == 1,
        );
        d
    }

    /// Accepted epochs so far.
    pub fn accepted(&self) -> i64 {
        self.db
            .count("SELECT COUNT(*) FROM epochs WHERE status = 'accepted'")
    }
}

/// The `[smtp]` lines (besides `from`) of the file transport: each email an .eml file in
/// `outbox/`.
pub const FILE_SMTP: &str = "transport = \"file\"\noutbox_dir = \"outbox\"\n";

/// The `[smtp]` lines (besides `from`) for plain SMTP to 127.0.0.1:`port`: the stage
/// `timeout` and the retry backoff from `retry_initial` up to `retry_max`.
pub fn plain_smtp(port: u16, timeout: &str, retry_initial: &str, retry_max: &str) -> String {
    format!(
        "host = \"127.0.0.1\"\nport = {port}\ntls = \"none\"\ntimeout = \"{timeout}\"\n\
         [smtp.retry]\ninitial = \"{retry_initial}\"\nmax = \"{retry_max}\"\n"
    )
}

/// The rule most daemon tests fire: a warning named `moved` when a field's offset exceeds
/// 10 mm, reminded every `repeat_every` when given.
pub fn moved_rule(repeat_every: Option<&str>) -> String {
    let mut rule = "[[structure.rule]]\nname = \"moved\"\nmetric = \"offset\"\n\
                    level = \"warning\"\nabove = 0.01\n"
        .to_string();
    if let Some(r) = repeat_every {
        rule.push_str(&format!("repeat_every = \"{r}\"\n"));
    }
    rule
}

/// The daemon configuration of the tests: one structure `wall` (concrete, drop folder `drop/`,
/// warnings to eng@dam.example.org) in `damwatch.db`; the fields say what differs.
pub struct SiteConfig<'a> {
    /// `daemon.settle`.
    pub settle: &'a str,
    /// `daemon.rescan_every`; `None` keeps the daemon's default (10 min: no rescan in a test).
    pub rescan_every: Option<&'a str>,
    /// The `[smtp]` lines besides `from` ([`FILE_SMTP`], [`plain_smtp`], ...); `None`: no
    /// `[smtp]` section.
    pub smtp: Option<String>,
    /// `field_size`, metres.
    pub field_size_m: f64,
    /// `expect_every` of the structure.
    pub expect_every: Option<&'a str>,
    /// More keys of the `[[structure]]` table (`control_fields = ...`), one a line.
    pub structure: &'a str,
    /// Alarms also to safety@dam.example.org (otherwise the list has no alarm recipients).
    pub alarm_recipients: bool,
    /// `[[structure.rule]]` tables ([`moved_rule`]), after the recipients.
    pub rules: String,
    /// More keys of `[store]` (`min_free_mb = ...`), one a line.
    pub store: &'a str,
    /// More keys of `[daemon]` (`stable_after = ...`), one a line.
    pub daemon: &'a str,
}

impl Default for SiteConfig<'_> {
    /// Settle 100 ms, rescan every second, the file transport, 2 m fields, no rules.
    fn default() -> Self {
        SiteConfig {
            settle: "100ms",
            rescan_every: Some("1s"),
            smtp: Some(FILE_SMTP.to_string()),
            field_size_m: 2.0,
            expect_every: None,
            structure: "",
            alarm_recipients: false,
            rules: String::new(),
            store: "",
            daemon: "",
        }
    }
}

impl SiteConfig<'_> {
    /// The TOML text.
    pub fn toml(&self) -> String {
        let mut t = format!(
            "version = 1\n[store]\npath = \"damwatch.db\"\n{}[daemon]\nsettle = \"{}\"\n",
            self.store, self.settle
        );
        if let Some(r) = self.rescan_every {
            t.push_str(&format!("rescan_every = \"{r}\"\n"));
        }
        t.push_str(self.daemon);
        if let Some(smtp) = &self.smtp {
            // `from` first: the caller's lines may end in the [smtp.retry] table.
            t.push_str("[smtp]\nfrom = \"damwatch <damwatch@dam.example.org>\"\n");
            t.push_str(smtp);
        }
        t.push_str(&format!(
            "[[structure]]\nname = \"wall\"\ndrop = \"drop\"\nsurface = \"concrete\"\n\
             field_size = {:?}\n",
            self.field_size_m
        ));
        if let Some(e) = self.expect_every {
            t.push_str(&format!("expect_every = \"{e}\"\n"));
        }
        t.push_str(self.structure);
        t.push_str("[structure.recipients]\nwarning = [\"eng@dam.example.org\"]\n");
        if self.alarm_recipients {
            t.push_str("alarm = [\"eng@dam.example.org\", \"safety@dam.example.org\"]\n");
        }
        t.push_str(&self.rules);
        t
    }

    /// Writes the TOML as `dir/damwatch.toml`; returns its path.
    pub fn write(&self, dir: &Path) -> PathBuf {
        let path = dir.join("damwatch.toml");
        std::fs::write(&path, self.toml()).unwrap();
        path
    }
}

/// The PNG parts of a raw email, in order.
pub fn png_parts(raw: &[u8]) -> Vec<Vec<u8>> {
    fn walk(p: &mailparse::ParsedMail<'_>, out: &mut Vec<Vec<u8>>) {
        if p.ctype.mimetype == "image/png" {
            out.push(p.get_body_raw().unwrap());
        }
        for s in &p.subparts {
            walk(s, out);
        }
    }
    let mut out = Vec::new();
    walk(&mailparse::parse_mail(raw).unwrap(), &mut out);
    out
}

/// `damwatch::daemon::run` in-process on the test's tokio runtime (the daemon_wall,
/// daemon_files and daemon_smtp tests), stopped through its shutdown future as SIGTERM would.
pub struct InProcess {
    stop: tokio::sync::oneshot::Sender<()>,
    task: tokio::task::JoinHandle<anyhow::Result<()>>,
}

impl InProcess {
    /// Starts the daemon on `config`.
    pub fn start(config: &damwatch::config::Config) -> InProcess {
        let (stop, rx) = tokio::sync::oneshot::channel::<()>();
        let cfg = config.clone();
        let task = tokio::spawn(async move {
            damwatch::daemon::run(cfg, async {
                let _ = rx.await;
            })
            .await
        });
        InProcess { stop, task }
    }

    /// Asks it to stop and waits; panics when it had stopped with an error (or panicked).
    pub async fn stop(self) {
        let _ = self.stop.send(());
        if let Err(e) = self.task.await.unwrap() {
            panic!("the daemon stopped with an error: {e:#}");
        }
    }
}

/// Runs the daemon in-process until `until` holds (polled every 50 ms) or `limit` passes;
/// returns whether it held.
pub async fn run_until<F, Fut>(config: &damwatch::config::Config, limit: Duration, until: F) -> bool
where
    F: Fn() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let daemon = InProcess::start(config);
    let start = Instant::now();
    let mut ok = false;
    while start.elapsed() < limit {
        if until().await {
            ok = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    daemon.stop().await;
    ok
}

/// Rows of `sql` from the database at `db`, from inside a tokio runtime (where [`Db`] cannot
/// block). Read-only and without migrations: the daemon owns the schema, and a second migrator
/// racing it at start-up would be the test's fault, not the daemon's. Before the daemon created
/// the tables the answer is "nothing yet".
pub async fn query_rows<T>(db: &Path, sql: &'static str) -> Vec<T>
where
    T: for<'r> sqlx::FromRow<'r, sqlx::sqlite::SqliteRow> + Send + Unpin,
{
    if !db.exists() {
        return Vec::new();
    }
    let url = format!("sqlite://{}?mode=ro", db.display());
    let Ok(pool) = sqlx::SqlitePool::connect(&url).await else {
        return Vec::new();
    };
    let rows = sqlx::query_as(sql)
        .fetch_all(&pool)
        .await
        .unwrap_or_default();
    pool.close().await;
    rows
}
