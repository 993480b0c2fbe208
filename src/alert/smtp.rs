//! Delivery of a built message: SMTP (STARTTLS, implicit TLS, or plain to localhost) or `.eml`
//! files in an outbox folder.
//!
//! In: a validated [`Smtp`] configuration (from the raw [`SmtpConfig`]) and a lettre
//! [`Message`]. Out: the server's final reply ([`ServerReply`]: code and text) once it accepted
//! the message, or a [`SendError`] with the stage that failed, the server's exact code and text
//! where it answered, and a [`FailureClass`]: `transient` (4xx, connection refused, timeouts,
//! dropped connections: retry later, see [`backoff`]) or `permanent` (5xx, authentication
//! refused, certificate or protocol problems: retrying will not help without a change).
//! Only a refusal of the message itself ([`SendError::message_refused`]: every recipient refused
//! for good, or the content refused after DATA) makes retrying that message pointless; a
//! connection, TLS, login or sender problem concerns every message alike, and the notifier keeps
//! retrying until a person fixed it.
//!
//! Recipients are offered one by one: a recipient the server refuses does not stop the others.
//! The message goes to every recipient it accepted, and the reply lists the refused ones
//! ([`ServerReply::refused`]) with the server's code and text.
//!
//! One [`Mailer`] is built at start-up: it reads the password (from `password_file`, else
//! `$CREDENTIALS_DIRECTORY/smtp-password`, systemd's `LoadCredential=`) and the optional CA
//! file once. The password lives in a [`Secret`], redacted in `Debug`, and never enters a log
//! line or an error. Each send opens one connection, speaks the whole dialogue and closes it:
//! the notifier marks an outbox row sent only after `Ok`.

use std::fmt;
use std::net::IpAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use lettre::Address;
use lettre::message::Mailbox;
use lettre::transport::smtp::authentication::{Credentials, Mechanism};
use lettre::transport::smtp::client::{
    AsyncSmtpConnection, Certificate, CertificateStore, TlsParameters,
};
use lettre::transport::smtp::commands::{Data, Mail, Rcpt};
use lettre::transport::smtp::extension::{ClientId, Extension, MailBodyParameter, MailParameter};
use lettre::transport::smtp::response::{Response, Severity};
use lettre::{AsyncFileTransport, AsyncTransport, Message, Tokio1Executor};
use serde::{Deserialize, Serialize};

use super::{ConfigError, key, parse_duration_key};

/// Name of the systemd credential holding the password.
pub const CREDENTIAL_NAME: &str = "smtp-password";
/// Longest accepted password file: anything larger is not a password.
const MAX_PASSWORD_BYTES: u64 = 4096;
/// Longest accepted CA file.
const MAX_CA_BYTES: u64 = 1 << 20;

/// How the connection is protected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum TlsMode {
    /// Plain connection upgraded with STARTTLS (port 587); refused if the server does not
    /// offer it.
    #[default]
    Starttls,
    /// Implicit TLS from the first byte (port 465).
    Tls,
    /// No encryption: only to localhost unless `allow_plain = true`.
    None,
}

/// Where messages go.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum TransportKind {
    /// An SMTP server.
    #[default]
    Smtp,
    /// `.eml` files in `outbox_dir` (for the demo and for sites without mail).
    File,
}

/// `[smtp.retry]`: exponential backoff of the notifier.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct RetryConfig {
    /// First wait after a transient failure (default `"30s"`).
    #[serde(default)]
    pub initial: Option<String>,
    /// Longest wait (default `"1h"`).
    #[serde(default)]
    pub max: Option<String>,
    /// Growth factor per attempt, ≥ 1 (default 2).
    #[serde(default)]
    pub factor: Option<f64>,
}

/// `[smtp]` as written in the config file (raw, not yet validated). It holds no secret (only
/// the password's path), so its `Debug` is the derived one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SmtpConfig {
    /// Server name or address (required for `transport = "smtp"`).
    #[serde(default)]
    pub host: Option<String>,
    /// Port (default: 587 for starttls, 465 for tls, 25 for none).
    #[serde(default)]
    pub port: Option<u16>,
    /// `starttls | tls | none`.
    #[serde(default)]
    pub tls: TlsMode,
    /// Allow `tls = "none"` to a host other than localhost.
    #[serde(default)]
    pub allow_plain: bool,
    /// PEM file of the CA that signed the server's certificate; when set, it is the only
    /// trusted root (a site's own CA, or a test's).
    #[serde(default)]
    pub ca_file: Option<PathBuf>,
    /// AUTH user name (no AUTH without it).
    #[serde(default)]
    pub username: Option<String>,
    /// File holding the password (default: `$CREDENTIALS_DIRECTORY/smtp-password`).
    #[serde(default)]
    pub password_file: Option<PathBuf>,
    /// Sender, e.g. `"damwatch <damwatch@dam.example.org>"`.
    pub from: String,
    /// `smtp | file`.
    #[serde(default)]
    pub transport: TransportKind,
    /// Folder for `.eml` files (required for `transport = "file"`).
    #[serde(default)]
    pub outbox_dir: Option<PathBuf>,
    /// Limit on each stage of the dialogue (connect, TLS, AUTH, message), default `"30s"`.
    #[serde(default)]
    pub timeout: Option<String>,
    /// Retry policy of the notifier.
    #[serde(default)]
    pub retry: RetryConfig,
    /// `[smtp.fallback]`: a second relay, offered every email the first one did not accept.
    #[serde(default)]
    pub fallback: Option<FallbackConfig>,
}

/// `[smtp.fallback]` as written: the server keys of a second relay (another provider, the
/// site's own mail server). It sends with the first relay's `from`, `timeout` and `retry`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct FallbackConfig {
    /// Server name or address (required).
    #[serde(default)]
    pub host: Option<String>,
    /// Port (default from `tls`, as for `[smtp]`).
    #[serde(default)]
    pub port: Option<u16>,
    /// `starttls | tls | none`.
    #[serde(default)]
    pub tls: TlsMode,
    /// Allow `tls = "none"` to a host other than localhost.
    #[serde(default)]
    pub allow_plain: bool,
    /// PEM file of the CA that signed its certificate.
    #[serde(default)]
    pub ca_file: Option<PathBuf>,
    /// AUTH user name (no AUTH without it).
    #[serde(default)]
    pub username: Option<String>,
    /// File holding its password (required with `username`: the systemd credential is the
    /// first relay's).
    #[serde(default)]
    pub password_file: Option<PathBuf>,
}

/// Exponential backoff: wait `initial · factor^attempt`, at most `max`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetryPolicy {
    /// First wait.
    pub initial: Duration,
    /// Longest wait.
    pub max: Duration,
    /// Growth per attempt, ≥ 1.
    pub factor: f64,
}

impl Default for RetryPolicy {
    fn default() -> Self {
        Self {
            initial: Duration::from_secs(30),
            max: Duration::from_secs(3600),
            factor: 2.0,
        }
    }
}

/// The wait before retry number `attempt` (0 = the first retry): `initial · factor^attempt`,
/// capped at `max`. Deterministic (no jitter: one daemon, one server).
pub fn backoff(attempt: u32, policy: &RetryPolicy) -> Duration {
    let secs = policy.initial.as_secs_f64() * policy.factor.powf(f64::from(attempt));
    if !secs.is_finite() || secs >= policy.max.as_secs_f64() {
        policy.max
    } else {
        Duration::from_secs_f64(secs.max(0.0))
    }
}

/// The validated `[smtp]` section.
#[derive(Debug, Clone, PartialEq)]
pub struct Smtp {
    /// `smtp` or `file`.
    pub transport: TransportKind,
    /// Server (empty for the file transport).
    pub host: String,
    /// Port.
    pub port: u16,
    /// Protection.
    pub tls: TlsMode,
    /// CA file (only trusted root when set).
    pub ca_file: Option<PathBuf>,
    /// AUTH user.
    pub username: Option<String>,
    /// Password file (`None`: the systemd credential).
    pub password_file: Option<PathBuf>,
    /// Sender.
    pub from: Mailbox,
    /// Outbox folder of the file transport.
    pub outbox_dir: Option<PathBuf>,
    /// Limit on each stage of the dialogue.
    pub timeout: Duration,
    /// Notifier's backoff.
    pub retry: RetryPolicy,
    /// The second relay (`[smtp.fallback]`), validated with this one's `from`, `timeout` and
    /// `retry`; it has no fallback of its own.
    pub fallback: Option<Box<Smtp>>,
}

/// True for `localhost`, 127.0.0.0/8 and ::1.
pub fn is_loopback_host(host: &str) -> bool {
    let h = host.trim_end_matches('.');
    if h.eq_ignore_ascii_case("localhost") {
        return true;
    }
    let h = h.trim_start_matches('[').trim_end_matches(']');
    h.parse::<IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

impl SmtpConfig {
    /// Validates the section (`at` is its key path, usually `smtp`). No I/O: the password and
    /// CA files are read by [`Mailer::new`].
    pub fn validate(&self, at: &str) -> Result<Smtp, ConfigError> {
        let from: Mailbox = self.from.parse().map_err(|e| {
            ConfigError::new(
                key(at, "from"),
                format!("invalid address {:?}: {e}", self.from),
            )
        })?;
        let timeout = parse_duration_key(self.timeout.as_deref(), at, "timeout")?
            .unwrap_or(Duration::from_secs(30));
        if timeout.is_zero() {
            return Err(ConfigError::new(key(at, "timeout"), "must be > 0"));
        }
        let rk = key(at, "retry");
        let d = RetryPolicy::default();
        let initial =
            parse_duration_key(self.retry.initial.as_deref(), &rk, "initial")?.unwrap_or(d.initial);
        let max = parse_duration_key(self.retry.max.as_deref(), &rk, "max")?.unwrap_or(d.max);
        let factor = self.retry.factor.unwrap_or(d.factor);
        if initial.is_zero() {
            return Err(ConfigError::new(key(&rk, "initial"), "must be > 0"));
        }
        if max < initial {
            return Err(ConfigError::new(
                key(&rk, "max"),
                format!("must be at least initial ({initial:?}), got {max:?}"),
            ));
        }
        if !(factor.is_finite() && factor >= 1.0) {
            return Err(ConfigError::new(
                key(&rk, "factor"),
                format!("must be a finite number ≥ 1, got {factor}"),
            ));
        }
        if self.password_file.is_some() && self.username.is_none() {
            return Err(ConfigError::new(
                key(at, "password_file"),
                "given without username: set username too (AUTH needs both)",
            ));
        }
        if let Some(u) = &self.username
            && u.is_empty()
        {
            return Err(ConfigError::new(key(at, "username"), "must not be empty"));
        }
        let (host, port) = match self.transport {
            TransportKind::File => {
                if self.outbox_dir.is_none() {
                    return Err(ConfigError::new(
                        key(at, "outbox_dir"),
                        "required with transport = \"file\"",
                    ));
                }
                (
                    self.host.clone().unwrap_or_default(),
                    self.port.unwrap_or(0),
                )
            }
            TransportKind::Smtp => {
                let host = match self.host.as_deref().map(str::trim) {
                    Some(h) if !h.is_empty() => h.to_string(),
                    _ => {
                        return Err(ConfigError::new(
                            key(at, "host"),
                            "required with transport = \"smtp\"",
                        ));
                    }
                };
                if self.tls == TlsMode::None && !self.allow_plain && !is_loopback_host(&host) {
                    return Err(ConfigError::new(
                        key(at, "tls"),
                        format!(
                            "tls = \"none\" to {host} is refused: the alarms and the password would cross the network unencrypted; use starttls or tls, or set allow_plain = true"
                        ),
                    ));
                }
                let port = self.port.unwrap_or(match self.tls {
                    TlsMode::Starttls => 587,
                    TlsMode::Tls => 465,
                    TlsMode::None => 25,
                });
                if port == 0 {
                    return Err(ConfigError::new(key(at, "port"), "must not be 0"));
                }
                (host, port)
            }
        };
        let fallback = match &self.fallback {
            None => None,
            Some(fb) => {
                let fk = key(at, "fallback");
                if self.transport != TransportKind::Smtp {
                    return Err(ConfigError::new(
                        fk,
                        "a fallback relay needs transport = \"smtp\"",
                    ));
                }
                if fb.username.is_some() && fb.password_file.is_none() {
                    return Err(ConfigError::new(
                        key(&fk, "password_file"),
                        "required with username (the systemd credential smtp-password is the \
                         first relay's)",
                    ));
                }
                let as_smtp = SmtpConfig {
                    host: fb.host.clone(),
                    port: fb.port,
                    tls: fb.tls,
                    allow_plain: fb.allow_plain,
                    ca_file: fb.ca_file.clone(),
                    username: fb.username.clone(),
                    password_file: fb.password_file.clone(),
                    from: self.from.clone(),
                    transport: TransportKind::Smtp,
                    outbox_dir: None,
                    timeout: self.timeout.clone(),
                    retry: self.retry.clone(),
                    fallback: None,
                };
                let v = as_smtp.validate(&fk)?;
                if v.host.eq_ignore_ascii_case(&host) && v.port == port {
                    return Err(ConfigError::new(
                        key(&fk, "host"),
                        format!(
                            "{host}:{port} is the first relay itself: a fallback must be another server"
                        ),
                    ));
                }
                Some(Box::new(v))
            }
        };
        Ok(Smtp {
            transport: self.transport,
            host,
            port,
            tls: self.tls,
            ca_file: self.ca_file.clone(),
            username: self.username.clone(),
            password_file: self.password_file.clone(),
            from,
            outbox_dir: self.outbox_dir.clone(),
            timeout,
            retry: RetryPolicy {
                initial,
                max,
                factor,
            },
            fallback,
        })
    }
}

/// A secret string: `Debug` and `Display` print `[redacted]`.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(String);

impl Secret {
    /// Wraps a secret.
    pub fn new(s: String) -> Self {
        Self(s)
    }

    /// The secret itself, for the one place that needs it.
    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl fmt::Debug for Secret {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("[redacted]")
    }
}

impl fmt::Display for Secret {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("[redacted]")
    }
}

/// Why a [`Mailer`] could not be set up (a start-up error).
#[derive(Debug, thiserror::Error)]
pub enum SetupError {
    /// The password file is missing, unreadable, empty or too large.
    #[error(
        "smtp password {path}: {reason}: write the mail account's password into it (one line; \
         root:damwatch, mode 640), or remove smtp.username if the server needs no login",
        path = path.display()
    )]
    Password {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// A user name but no password source.
    #[error(
        "smtp.username is set but there is no password: set smtp.password_file, or run under systemd with LoadCredential={CREDENTIAL_NAME}:<file>"
    )]
    NoPassword,
    /// The CA file is unreadable or not PEM.
    #[error("smtp.ca_file {path}: {reason}")]
    CaFile {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// TLS parameters could not be built.
    #[error("smtp TLS setup for {host}: {reason}")]
    Tls {
        /// Server.
        host: String,
        /// Why.
        reason: String,
    },
}

/// Transient or permanent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FailureClass {
    /// Retry later with backoff (4xx, refused, timeout, dropped connection).
    Transient,
    /// Retrying will not help without a change (5xx, authentication, TLS, protocol).
    Permanent,
}

impl fmt::Display for FailureClass {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            FailureClass::Transient => "transient",
            FailureClass::Permanent => "permanent",
        })
    }
}

/// The dialogue stage that failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// TCP connect, implicit TLS handshake, greeting, EHLO.
    Connect,
    /// STARTTLS and the handshake after it.
    Starttls,
    /// AUTH.
    Auth,
    /// MAIL FROM, RCPT TO, DATA and the message.
    Message,
    /// Writing the `.eml` file.
    File,
}

impl fmt::Display for Stage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Stage::Connect => "connect",
            Stage::Starttls => "starttls",
            Stage::Auth => "auth",
            Stage::Message => "message",
            Stage::File => "file",
        })
    }
}

/// What the server said when it accepted the message.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ServerReply {
    /// Reply code (250 for SMTP; 250 for a written file too).
    pub code: u16,
    /// Reply text, lines joined by newlines (for the file transport: the file written).
    pub text: String,
    /// When the fallback relay delivered: why the first relay did not.
    #[serde(default)]
    pub fallback_after: Option<String>,
    /// Recipients the server refused at RCPT TO while it accepted others (the message went to
    /// those others only), in envelope order.
    #[serde(default)]
    pub refused: Vec<Refusal>,
}

/// A recipient the server refused.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Refusal {
    /// The address as in the envelope.
    pub address: String,
    /// `transient` (4xx: try this recipient again later) or `permanent` (5xx).
    pub class: FailureClass,
    /// The server's reply code.
    pub code: u16,
    /// The server's text.
    pub text: String,
}

impl fmt::Display for Refusal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} ({} {})", self.address, self.code, self.text)
    }
}

impl fmt::Display for ServerReply {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} {}", self.code, self.text)
    }
}

/// A failed delivery.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error, Serialize, Deserialize)]
#[error("sending to {server} failed at {stage} ({class}): {}{text}", code.map_or_else(String::new, |c| format!("{c} ")))]
pub struct SendError {
    /// `host:port`, or the outbox folder.
    pub server: String,
    /// Stage that failed.
    pub stage: Stage,
    /// Retry or not.
    pub class: FailureClass,
    /// The server's reply code, when it answered.
    pub code: Option<u16>,
    /// The server's text, or the local reason.
    pub text: String,
    /// True when the server refused this message itself (every recipient, or the content
    /// after DATA) rather than the connection, the TLS handshake, the login or the sender,
    /// which concern every message alike.
    #[serde(default)]
    pub message_refused: bool,
}

impl SendError {
    /// True when the failure is of the transient kind (4xx, unreachable, timeout).
    pub fn is_transient(&self) -> bool {
        self.class == FailureClass::Transient
    }

    /// True when sending this message again cannot succeed without changing it: a permanent
    /// refusal of the message itself. Every other failure (connection, TLS, login, sender,
    /// anything transient) is retried by the notifier, since a person can fix it (a renewed
    /// certificate, the new password) and the alarm must then still go out.
    pub fn is_permanent_for_message(&self) -> bool {
        self.class == FailureClass::Permanent && self.message_refused
    }
}

/// Sends messages with one validated configuration.
pub struct Mailer {
    smtp: Smtp,
    password: Option<Secret>,
    tls: Option<TlsParameters>,
    /// The second relay's mailer (`[smtp.fallback]`).
    fallback: Option<Box<Mailer>>,
}

impl fmt::Debug for Mailer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Mailer")
            .field("smtp", &self.smtp)
            .field("password", &self.password)
            .field("tls", &self.tls.is_some())
            .field("fallback", &self.fallback)
            .finish()
    }
}

fn read_small(path: &Path, max: u64) -> Result<Vec<u8>, String> {
    let meta = std::fs::metadata(path).map_err(|e| e.to_string())?;
    if meta.len() > max {
        return Err(format!("{} bytes, more than the {max} allowed", meta.len()));
    }
    std::fs::read(path).map_err(|e| e.to_string())
}

fn read_password(path: &Path) -> Result<Secret, SetupError> {
    let err = |reason: String| SetupError::Password {
        path: path.to_path_buf(),
        reason,
    };
    let bytes = read_small(path, MAX_PASSWORD_BYTES).map_err(err)?;
    let mut s = String::from_utf8(bytes).map_err(|_| err("not UTF-8".to_string()))?;
    // Files written by editors and `echo` end with a newline that is not part of the password.
    if s.ends_with('\n') {
        s.pop();
        if s.ends_with('\r') {
            s.pop();
        }
    }
    if s.is_empty() {
        return Err(err("empty".to_string()));
    }
    Ok(Secret::new(s))
}

impl Mailer {
    /// Sets up delivery: reads the password (from `password_file`, else
    /// `$CREDENTIALS_DIRECTORY/smtp-password`) and the CA file.
    pub fn new(smtp: &Smtp) -> Result<Self, SetupError> {
        let dir = std::env::var_os("CREDENTIALS_DIRECTORY").map(PathBuf::from);
        Self::with_credentials_directory(smtp, dir.as_deref())
    }

    /// As [`Mailer::new`], with the credentials directory given (tests; no environment).
    pub fn with_credentials_directory(
        smtp: &Smtp,
        credentials_directory: Option<&Path>,
    ) -> Result<Self, SetupError> {
        let password = match (&smtp.username, &smtp.password_file, credentials_directory) {
            (None, _, _) => None,
            (Some(_), Some(p), _) => Some(read_password(p)?),
            (Some(_), None, Some(dir)) => Some(read_password(&dir.join(CREDENTIAL_NAME))?),
            (Some(_), None, None) => return Err(SetupError::NoPassword),
        };
        let tls = if smtp.transport == TransportKind::Smtp && smtp.tls != TlsMode::None {
            let mut b = TlsParameters::builder(smtp.host.clone());
            if let Some(ca) = &smtp.ca_file {
                let pem = read_small(ca, MAX_CA_BYTES).map_err(|reason| SetupError::CaFile {
                    path: ca.clone(),
                    reason,
                })?;
                let cert = Certificate::from_pem(&pem).map_err(|e| SetupError::CaFile {
                    path: ca.clone(),
                    reason: format!("not a PEM certificate: {e}"),
                })?;
                b = b
                    .certificate_store(CertificateStore::None)
                    .add_root_certificate(cert);
            }
            Some(b.build_rustls().map_err(|e| SetupError::Tls {
                host: smtp.host.clone(),
                reason: e.to_string(),
            })?)
        } else {
            None
        };
        // The fallback's password comes from its own file only (validated so).
        let fallback = smtp
            .fallback
            .as_deref()
            .map(|f| Self::with_credentials_directory(f, None).map(Box::new))
            .transpose()?;
        Ok(Self {
            smtp: smtp.clone(),
            password,
            tls,
            fallback,
        })
    }

    /// The second relay's mailer, if `[smtp.fallback]` is configured.
    pub fn fallback(&self) -> Option<&Mailer> {
        self.fallback.as_deref()
    }

    /// The configuration this mailer sends with.
    pub fn config(&self) -> &Smtp {
        &self.smtp
    }

    /// `host:port` (or the outbox folder) of this relay.
    pub fn server(&self) -> String {
        match self.smtp.transport {
            TransportKind::File => self
                .smtp
                .outbox_dir
                .as_deref()
                .map_or_else(String::new, |d| d.display().to_string()),
            TransportKind::Smtp => {
                if self.smtp.host.contains(':') {
                    format!("[{}]:{}", self.smtp.host, self.smtp.port)
                } else {
                    format!("{}:{}", self.smtp.host, self.smtp.port)
                }
            }
        }
    }

    /// Delivers `message` to its envelope recipients. `Ok` only after the server's final
    /// positive reply to the message data (or after the file is written).
    pub async fn send(&self, message: &Message) -> Result<ServerReply, SendError> {
        self.send_raw(message.envelope(), &message.formatted())
            .await
    }

    /// Delivers an already formatted message (`bytes`, e.g. kept in the outbox so every retry
    /// sends exactly the same email) to `envelope`. Same guarantees as [`Mailer::send`].
    ///
    /// A message this relay does not accept (any failure: refused, unreachable, login, TLS) is
    /// offered to the fallback relay at once, when there is one: the reply then says so in
    /// [`ServerReply::fallback_after`]. When both fail, the error holds both failures and is
    /// transient if either was (so that the notifier keeps retrying).
    pub async fn send_raw(
        &self,
        envelope: &lettre::address::Envelope,
        bytes: &[u8],
    ) -> Result<ServerReply, SendError> {
        let first = self.send_here(envelope, bytes).await;
        let (Err(e), Some(fb)) = (&first, &self.fallback) else {
            return first;
        };
        match fb.send_here(envelope, bytes).await {
            Ok(mut reply) => {
                reply.fallback_after = Some(e.to_string());
                Ok(reply)
            }
            Err(e2) => Err(SendError {
                server: format!("{} and the fallback {}", e.server, e2.server),
                stage: e2.stage,
                class: if e.is_transient() || e2.is_transient() {
                    FailureClass::Transient
                } else {
                    FailureClass::Permanent
                },
                code: e2.code,
                // Given up only when both relays refused the message itself: a first relay
                // that only refused the login may accept it once the password is fixed.
                message_refused: e.message_refused && e2.message_refused,
                // The fallback's failure is the stage and code above; the first relay's
                // follows in words.
                text: format!(
                    "{} (the fallback); the first relay failed at {} ({}): {}{}",
                    e2.text,
                    e.stage,
                    e.class,
                    e.code.map_or_else(String::new, |c| format!("{c} ")),
                    e.text
                ),
            }),
        }
    }

    /// Delivers through this relay only (no fallback): what `damwatch test-email` checks each
    /// relay with.
    pub async fn send_here(
        &self,
        envelope: &lettre::address::Envelope,
        bytes: &[u8],
    ) -> Result<ServerReply, SendError> {
        match self.smtp.transport {
            TransportKind::File => self.send_file(envelope, bytes).await,
            TransportKind::Smtp => self.send_smtp(envelope, bytes).await,
        }
    }

    async fn send_file(
        &self,
        envelope: &lettre::address::Envelope,
        bytes: &[u8],
    ) -> Result<ServerReply, SendError> {
        let fail = |text: String| SendError {
            server: self.server(),
            stage: Stage::File,
            // A full disk or a missing folder is fixed by a person, but the row must not be
            // lost: transient, so the notifier keeps it and retries.
            class: FailureClass::Transient,
            code: None,
            text,
            message_refused: false,
        };
        let dir = self
            .smtp
            .outbox_dir
            .as_deref()
            .ok_or_else(|| fail("no outbox_dir configured".to_string()))?;
        tokio::fs::create_dir_all(dir)
            .await
            .map_err(|e| fail(format!("cannot create the outbox folder: {e}")))?;
        let transport = AsyncFileTransport::<Tokio1Executor>::new(dir);
        let id = transport
            .send_raw(envelope, bytes)
            .await
            .map_err(|e| fail(e.to_string()))?;
        Ok(ServerReply {
            code: 250,
            text: format!("written to {}", dir.join(format!("{id}.eml")).display()),
            fallback_after: None,
            refused: Vec::new(),
        })
    }

    async fn send_smtp(
        &self,
        envelope: &lettre::address::Envelope,
        bytes: &[u8],
    ) -> Result<ServerReply, SendError> {
        let limit = self.smtp.timeout;
        let hello = ClientId::default();
        let implicit = match self.smtp.tls {
            TlsMode::Tls => self.tls.clone(),
            TlsMode::Starttls | TlsMode::None => None,
        };
        let mut conn = self
            .stage(
                Stage::Connect,
                AsyncSmtpConnection::connect_tokio1(
                    (self.smtp.host.as_str(), self.smtp.port),
                    Some(limit),
                    &hello,
                    implicit,
                    None,
                ),
            )
            .await?;
        let result = self.dialogue(&mut conn, &hello, envelope, bytes).await;
        match &result {
            // The message is accepted: QUIT is a courtesy, its failure changes nothing.
            Ok(_) => {
                let _ = tokio::time::timeout(limit, conn.quit()).await;
            }
            // The server answered with a refusal: the stream is intact, say QUIT politely.
            Err(e) if e.code.is_some() => {
                let _ = tokio::time::timeout(limit, conn.abort()).await;
            }
            // A broken stream (a failed TLS upgrade leaves none at all): just close it, since
            // writing QUIT into it is at best useless.
            Err(_) => drop(conn),
        }
        result
    }

    async fn dialogue(
        &self,
        conn: &mut AsyncSmtpConnection,
        hello: &ClientId,
        envelope: &lettre::address::Envelope,
        bytes: &[u8],
    ) -> Result<ServerReply, SendError> {
        if self.smtp.tls == TlsMode::Starttls {
            let Some(params) = self.tls.clone() else {
                return Err(self.local(Stage::Starttls, "no TLS parameters (internal)"));
            };
            if !conn.can_starttls() {
                return Err(self.local(
                    Stage::Starttls,
                    "the server does not offer STARTTLS: refusing to continue unencrypted (set tls = \"tls\" for implicit TLS, or tls = \"none\" for a local relay)",
                ));
            }
            self.stage(Stage::Starttls, conn.starttls(params, hello))
                .await?;
        }
        if let (Some(user), Some(password)) = (&self.smtp.username, &self.password) {
            let creds = Credentials::new(user.clone(), password.expose().to_string());
            self.stage(
                Stage::Auth,
                conn.auth(&[Mechanism::Plain, Mechanism::Login], &creds),
            )
            .await?;
        }
        self.transfer(conn, envelope, bytes).await
    }

    /// MAIL FROM, one RCPT TO per recipient, DATA and the message. A recipient the server
    /// refuses is skipped and reported in the reply; the message goes to the others. Only when
    /// it refused every recipient is that the error (permanent for the message when every
    /// refusal was permanent).
    async fn transfer(
        &self,
        conn: &mut AsyncSmtpConnection,
        envelope: &lettre::address::Envelope,
        bytes: &[u8],
    ) -> Result<ServerReply, SendError> {
        // The same MAIL parameters as lettre's own `send` (RFC 6531 SMTPUTF8, RFC 6152 8BITMIME).
        let mut options = Vec::new();
        let non_ascii = envelope
            .from()
            .into_iter()
            .chain(envelope.to())
            .any(|a: &Address| !AsRef::<str>::as_ref(a).is_ascii());
        if non_ascii {
            if !conn.server_info().supports_feature(Extension::SmtpUtfEight) {
                return Err(self.local(
                    Stage::Message,
                    "an address is not ASCII and the server does not support SMTPUTF8",
                ));
            }
            options.push(MailParameter::SmtpUtfEight);
        }
        if !bytes.is_ascii() {
            if !conn.server_info().supports_feature(Extension::EightBitMime) {
                return Err(self.local(
                    Stage::Message,
                    "the message is not ASCII and the server does not support 8BITMIME",
                ));
            }
            options.push(MailParameter::Body(MailBodyParameter::EightBitMime));
        }
        self.stage(
            Stage::Message,
            conn.command(Mail::new(envelope.from().cloned(), options)),
        )
        .await?;
        let mut accepted = 0usize;
        let mut refused = Vec::new();
        for to in envelope.to() {
            match self
                .stage(Stage::Message, conn.command(Rcpt::new(to.clone(), vec![])))
                .await
            {
                Ok(_) => accepted += 1,
                // The server answered: this recipient is refused, the dialogue goes on.
                Err(e) if e.code.is_some() => refused.push(Refusal {
                    address: to.to_string(),
                    class: e.class,
                    code: e.code.unwrap_or_default(),
                    text: e.text,
                }),
                // A timeout or a broken connection ends the dialogue.
                Err(e) => return Err(e),
            }
        }
        if accepted == 0 {
            let permanent = refused.iter().all(|r| r.class == FailureClass::Permanent);
            let text = refused
                .iter()
                .map(Refusal::to_string)
                .collect::<Vec<_>>()
                .join("; ");
            return Err(SendError {
                server: self.server(),
                stage: Stage::Message,
                class: if permanent {
                    FailureClass::Permanent
                } else {
                    FailureClass::Transient
                },
                code: refused.first().map(|r| r.code),
                text: format!("every recipient was refused: {text}"),
                message_refused: permanent && !refused.is_empty(),
            });
        }
        self.stage(Stage::Message, conn.command(Data)).await?;
        let response = self
            .stage(Stage::Message, conn.message(bytes))
            .await
            .map_err(|mut e| {
                // A 5xx to the content (552 too large, 554 rejected) refuses this message.
                e.message_refused = e.code.is_some() && e.class == FailureClass::Permanent;
                e
            })?;
        let mut r = reply(&response);
        r.refused = refused;
        Ok(r)
    }

    fn local(&self, stage: Stage, text: &str) -> SendError {
        SendError {
            server: self.server(),
            stage,
            class: FailureClass::Permanent,
            code: None,
            text: text.to_string(),
            message_refused: false,
        }
    }

    /// Runs one stage under the timeout and classifies its failure.
    async fn stage<T>(
        &self,
        stage: Stage,
        fut: impl Future<Output = Result<T, lettre::transport::smtp::Error>>,
    ) -> Result<T, SendError> {
        match tokio::time::timeout(self.smtp.timeout, fut).await {
            Ok(Ok(v)) => Ok(v),
            Ok(Err(e)) => Err(classify(self.server(), stage, &e)),
            Err(_) => Err(SendError {
                server: self.server(),
                stage,
                class: FailureClass::Transient,
                code: None,
                text: format!("no answer within {:?}", self.smtp.timeout),
                message_refused: false,
            }),
        }
    }
}

fn reply(r: &Response) -> ServerReply {
    ServerReply {
        code: u16::from(r.code()),
        text: r.message().collect::<Vec<_>>().join("\n"),
        fallback_after: None,
        refused: Vec::new(),
    }
}

/// The full chain of an error's sources, `: `-joined (lettre puts the server text there).
fn chain(e: &dyn std::error::Error) -> String {
    let mut parts = Vec::new();
    let mut cur = e.source();
    while let Some(s) = cur {
        parts.push(s.to_string());
        cur = s.source();
    }
    parts.join(": ")
}

/// True when an I/O error in the chain is the TLS layer's refusal (a certificate not trusted,
/// a name mismatch, no common protocol): rustls reports those through tokio-rustls as
/// `InvalidData`, which lettre files under its connection errors. TCP trouble (refused, reset,
/// timed out) has other kinds, so it stays transient.
fn is_tls_refusal(e: &lettre::transport::smtp::Error) -> bool {
    let mut cur: Option<&(dyn std::error::Error + 'static)> = std::error::Error::source(e);
    while let Some(s) = cur {
        if let Some(io) = s.downcast_ref::<std::io::Error>()
            && io.kind() == std::io::ErrorKind::InvalidData
        {
            return true;
        }
        cur = s.source();
    }
    false
}

/// Classifies a lettre error at `stage` (see the module doc for the rule).
fn classify(server: String, stage: Stage, e: &lettre::transport::smtp::Error) -> SendError {
    let (class, code, text) = if let Some(code) = e.status() {
        // The server answered with a negative reply: its first digit decides.
        let class = match code.severity {
            Severity::TransientNegativeCompletion => FailureClass::Transient,
            _ => FailureClass::Permanent,
        };
        (class, Some(u16::from(code)), chain(e))
    } else if e.is_timeout() {
        (FailureClass::Transient, None, format!("timed out: {e}"))
    } else if e.is_tls() || is_tls_refusal(e) {
        (FailureClass::Permanent, None, format!("TLS: {e}"))
    } else if e.is_client() {
        (FailureClass::Permanent, None, e.to_string())
    } else {
        // Connection refused, reset, closed mid-dialogue, unparsable reply: the network or the
        // server is having a bad moment.
        (FailureClass::Transient, None, e.to_string())
    };
    SendError {
        server,
        stage,
        class,
        code,
        text,
        message_refused: false,
    }
}

/// Builds and sends a test message to `to` (the function behind `damwatch test-email`).
/// Returns the server's final reply.
pub async fn send_test(config: &SmtpConfig, to: &str) -> anyhow::Result<ServerReply> {
    let smtp = config.validate("smtp")?;
    let to: Mailbox = to
        .parse()
        .map_err(|e| anyhow::anyhow!("test-email recipient {to:?}: {e}"))?;
    let mailer = Mailer::new(&smtp)?;
    let message = test_message(&smtp, &[to], chrono::Utc::now(), "")?;
    Ok(mailer.send(&message).await?)
}

/// The test message of `damwatch test-email`: from the configured sender to `to`, dated `now`.
/// `relay` (`""`, or `fallback.` for the second relay's test) goes into the Message-ID, so that
/// two tests built in the same millisecond still differ.
pub fn test_message(
    smtp: &Smtp,
    to: &[Mailbox],
    now: chrono::DateTime<chrono::Utc>,
    relay: &str,
) -> anyhow::Result<Message> {
    let mut builder = Message::builder().from(smtp.from.clone());
    for t in to {
        builder = builder.to(t.clone());
    }
    builder
        .subject(format!(
            "[TEST] damwatch mail delivery ({})",
            now.format("%Y-%m-%d %H:%M UTC")
        ))
        .message_id(Some(format!(
            "<damwatch.test.{relay}{}@{}>",
            now.timestamp_millis(),
            smtp.from.email.domain()
        )))
        .user_agent(format!("damwatch {}", env!("CARGO_PKG_VERSION")))
        .body(format!(
            "This is a test message from damwatch {}.\nIf you read it, alarm emails reach you.\n",
            env!("CARGO_PKG_VERSION")
        ))
        .map_err(|e| anyhow::anyhow!("test-email: cannot build the message: {e}"))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    fn base() -> SmtpConfig {
        SmtpConfig {
            host: Some("mail.example.org".into()),
            port: None,
            tls: TlsMode::Starttls,
            allow_plain: false,
            ca_file: None,
            username: None,
            password_file: None,
            from: "damwatch <dw@dam.example.org>".into(),
            transport: TransportKind::Smtp,
            outbox_dir: None,
            timeout: None,
            retry: RetryConfig::default(),
            fallback: None,
        }
    }

    #[test]
    fn backoff_grows_by_the_factor_and_stops_at_the_cap() {
        let p = RetryPolicy {
            initial: Duration::from_secs(30),
            max: Duration::from_secs(600),
            factor: 2.0,
        };
        // 30·2^k: 30, 60, 120, 240, 480, then 960 > 600 is capped.
        let got: Vec<u64> = (0..7).map(|a| backoff(a, &p).as_secs()).collect();
        assert_eq!(got, [30, 60, 120, 240, 480, 600, 600]);
        assert_eq!(backoff(u32::MAX, &p), p.max);
    }

    #[test]
    fn plain_smtp_only_to_loopback_unless_allowed() {
        for h in [
            "localhost",
            "127.0.0.1",
            "127.4.5.6",
            "::1",
            "[::1]",
            "LOCALHOST.",
        ] {
            assert!(is_loopback_host(h), "{h}");
        }
        for h in [
            "mail.example.org",
            "10.0.0.1",
            "128.0.0.1",
            "localhost.example.org",
        ] {
            assert!(!is_loopback_host(h), "{h}");
        }
        let mut c = base();
        c.tls = TlsMode::None;
        let e = c.validate("smtp").unwrap_err();
        assert_eq!(e.key, "smtp.tls");
        assert!(e.reason.contains("mail.example.org"), "{e}");
        c.allow_plain = true;
        assert_eq!(c.validate("smtp").unwrap().port, 25);
        c.allow_plain = false;
        c.host = Some("127.0.0.1".into());
        assert!(c.validate("smtp").is_ok());
    }

    #[test]
    fn validation_names_keys() {
        let mut c = base();
        c.from = "nobody".into();
        assert_eq!(c.validate("smtp").unwrap_err().key, "smtp.from");
        let mut c = base();
        c.transport = TransportKind::File;
        assert_eq!(c.validate("smtp").unwrap_err().key, "smtp.outbox_dir");
        let mut c = base();
        c.retry.factor = Some(0.5);
        assert_eq!(c.validate("smtp").unwrap_err().key, "smtp.retry.factor");
        let mut c = base();
        c.retry.initial = Some("2h".into());
        assert_eq!(c.validate("smtp").unwrap_err().key, "smtp.retry.max");
        let mut c = base();
        c.password_file = Some("/nonexistent".into());
        assert_eq!(c.validate("smtp").unwrap_err().key, "smtp.password_file");
        assert_eq!(base().validate("smtp").unwrap().port, 587);
        let toml_err = toml::from_str::<SmtpConfig>("from = \"a@b.c\"\npasword = \"x\"\n");
        assert!(toml_err.unwrap_err().to_string().contains("pasword"));
    }

    #[test]
    fn password_is_read_trimmed_and_never_shown() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(CREDENTIAL_NAME), "s3cr3t-PW\n").unwrap();
        let mut c = base();
        c.username = Some("dw".into());
        let smtp = c.validate("smtp").unwrap();
        let m = Mailer::with_credentials_directory(&smtp, Some(dir.path())).unwrap();
        assert_eq!(m.password.as_ref().unwrap().expose(), "s3cr3t-PW");
        let shown = format!("{m:?}");
        assert!(!shown.contains("s3cr3t"), "{shown}");
        assert!(shown.contains("[redacted]"));
        assert!(matches!(
            Mailer::with_credentials_directory(&smtp, None),
            Err(SetupError::NoPassword)
        ));
        std::fs::write(dir.path().join(CREDENTIAL_NAME), "\n").unwrap();
        let e = Mailer::with_credentials_directory(&smtp, Some(dir.path())).unwrap_err();
        assert!(e.to_string().contains("empty"), "{e}");
    }
}
