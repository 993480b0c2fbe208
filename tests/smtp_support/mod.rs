//! The loopback SMTP server of tests/smtp/ (Python's aiosmtpd in a venv that
//! tests/smtp/make_venv.sh creates on first use), shared by every test that delivers mail over
//! a real SMTP conversation (smtp, ops_cli, daemon_smtp, and the binary daemon tests through
//! daemon_support).
//!
//! In: a mode (`plain`, `starttls`, `tls`), an optional `USER:PASSWORD` and optionally a fixed
//! port. Out: a running server (killed and reaped on drop, pass or fail) and the messages it
//! accepted, read back from the files it wrote (NNNN.eml with NNNN.json beside it), so the tests
//! check what arrived instead of trusting the client's word. Without a venv (no network, no
//! python3) `start` prints that the test skipped and why, and returns `None`.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::Duration;

/// The folder of server.py, make_venv.sh and the venv.
pub fn smtp_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/smtp")
}

/// The venv's python (made by make_venv.sh once per test binary); `Err` says why not.
pub fn python() -> Result<PathBuf, String> {
    static PY: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    PY.get_or_init(|| {
        let out = Command::new("sh")
            .arg(smtp_dir().join("make_venv.sh"))
            .output()
            .map_err(|e| format!("cannot run make_venv.sh: {e}"))?;
        if !out.status.success() {
            return Err(format!(
                "make_venv.sh failed ({}): {}",
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            ));
        }
        Ok(smtp_dir().join(".venv/bin/python"))
    })
    .clone()
}

/// Prints (to both streams, so it shows with and without `--nocapture`) that `test` skipped
/// because there is no SMTP test server, and why.
pub fn say_skipped(test: &str, why: &str) {
    println!("{test}: skipped: no SMTP test server: {why}");
    eprintln!("{test}: skipped: no SMTP test server: {why}");
}

/// A running server.py; killed (and reaped) on drop.
pub struct SmtpServer {
    child: Child,
    /// Its port on 127.0.0.1.
    pub port: u16,
    /// Where it writes NNNN.eml and NNNN.json (and ca.pem, other-ca.pem in the TLS modes).
    pub out: tempfile::TempDir,
    /// Its stderr (aiosmtpd's log), shown when it fails to start. A file rather than a pipe:
    /// nobody drains a pipe while a long test runs, and a full one would stall the server.
    stderr: tempfile::NamedTempFile,
}

impl Drop for SmtpServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl SmtpServer {
    /// Starts `server.py --mode MODE [--auth USER:PASSWORD]` on a free port; `None`, after
    /// printing that `test` skipped and why, when the venv cannot be made.
    pub fn start(test: &str, mode: &str, auth: Option<&str>) -> Option<SmtpServer> {
        Self::start_on(test, mode, auth, None)
    }

    /// As [`SmtpServer::start`], on `port` when given (a server that comes back where the
    /// client already looks for it); panics if it did not listen there.
    pub fn start_on(
        test: &str,
        mode: &str,
        auth: Option<&str>,
        port: Option<u16>,
    ) -> Option<SmtpServer> {
        let py = match python() {
            Ok(p) => p,
            Err(why) => {
                say_skipped(test, &why);
                return None;
            }
        };
        let out = tempfile::tempdir().unwrap();
        let stderr = tempfile::NamedTempFile::new().unwrap();
        let mut cmd = Command::new(py);
        cmd.arg(smtp_dir().join("server.py"))
            .args(["--mode", mode, "--out"])
            .arg(out.path())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(stderr.reopen().unwrap());
        if let Some(a) = auth {
            cmd.args(["--auth", a]);
        }
        if let Some(p) = port {
            cmd.args(["--port", &p.to_string()]);
        }
        let mut child = cmd.spawn().unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut line = String::new();
            let _ = BufReader::new(stdout).read_line(&mut line);
            let _ = tx.send(line);
        });
        // Python start-up, imports and a trustme CA take well under a second here; 20 s only
        // guards against a wedged interpreter on a loaded CI machine.
        let line = rx.recv_timeout(Duration::from_secs(20)).unwrap_or_default();
        let said: Option<u16> = line
            .strip_prefix("READY ")
            .and_then(|p| p.trim().parse().ok());
        let server = SmtpServer {
            child,
            port: said.unwrap_or(0),
            out,
            stderr,
        };
        match said {
            Some(p) if port.is_none_or(|want| want == p) => Some(server),
            _ => {
                let err = std::fs::read_to_string(server.stderr.path()).unwrap_or_default();
                // Dropping `server` kills the process before the panic unwinds past it.
                drop(server);
                panic!(
                    "the test SMTP server did not start{} (said {line:?}): {err}",
                    port.map(|p| format!(" on port {p}")).unwrap_or_default()
                );
            }
        }
    }

    /// A file in the server's output folder (`ca.pem`, `0001.eml`, ...).
    pub fn path(&self, name: &str) -> PathBuf {
        self.out.path().join(name)
    }

    /// Message `n` (1-based, in arrival order): raw bytes and the server's envelope record;
    /// panics when either file is missing.
    pub fn message(&self, n: u32) -> (Vec<u8>, serde_json::Value) {
        let eml = std::fs::read(self.path(&format!("{n:04}.eml"))).unwrap();
        let meta = std::fs::read(self.path(&format!("{n:04}.json"))).unwrap();
        (eml, serde_json::from_slice(&meta).unwrap())
    }

    /// Accepted messages, in arrival order: raw bytes and the server's envelope record.
    pub fn messages(&self) -> Vec<(Vec<u8>, serde_json::Value)> {
        let mut names = self.eml_names();
        names.sort();
        names
            .iter()
            .map(|n| {
                let eml = std::fs::read(self.path(n)).unwrap();
                let meta = std::fs::read(self.path(&n.replace(".eml", ".json")))
                    .unwrap_or_else(|_| b"{}".to_vec());
                (eml, serde_json::from_slice(&meta).unwrap())
            })
            .collect()
    }

    /// The number of accepted messages.
    pub fn count(&self) -> usize {
        self.eml_names().len()
    }

    /// Names of the complete NNNN.eml files (the server writes `.NNNN.eml.tmp` first).
    fn eml_names(&self) -> Vec<String> {
        std::fs::read_dir(self.out.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".eml") && !n.starts_with('.'))
            .collect()
    }
}

/// The client side of the loopback server: plain SMTP (or `tls`) to 127.0.0.1:`port`, from
/// damwatch@dam.example.org, no login, default retries.
pub fn client_config(
    port: u16,
    tls: damwatch::alert::smtp::TlsMode,
) -> damwatch::alert::smtp::SmtpConfig {
    use damwatch::alert::smtp::{RetryConfig, SmtpConfig, TransportKind};
    SmtpConfig {
        host: Some("127.0.0.1".into()),
        port: Some(port),
        tls,
        allow_plain: false,
        ca_file: None,
        username: None,
        password_file: None,
        from: "damwatch <damwatch@dam.example.org>".into(),
        transport: TransportKind::Smtp,
        outbox_dir: None,
        // Loopback answers in milliseconds; 5 s per stage is slack for a busy CI machine.
        timeout: Some("5s".into()),
        retry: RetryConfig::default(),
        fallback: None,
    }
}

/// The mailer of `c`, without a credentials directory.
pub fn client_mailer(c: &damwatch::alert::smtp::SmtpConfig) -> damwatch::alert::smtp::Mailer {
    damwatch::alert::smtp::Mailer::with_credentials_directory(&c.validate("smtp").unwrap(), None)
        .unwrap()
}
