//! The configuration file: TOML in, a validated [`Config`] out.
//!
//! Two stages (raw, then validated): the file is deserialised into `Raw*` structs that reject
//! unknown keys (a typo is an error, not a silently ignored setting), then validation
//! checks ranges, resolves relative paths against the file's directory, parses durations and
//! fills defaults. Every error names the file and the key (`structure[klimkowka].min_fill`).
//!
//! The shape (DESIGN.md, Configuration): `version = 1`, `[store]`, `[daemon]`, `[smtp]`, and
//! `[[structure]]` with its `recipients` and `[[structure.rule]]`. The store and the structures'
//! analysis keys are used by `ingest`, `report` and `trend`; `[daemon]`, `[smtp]`, recipients and
//! rules are validated here for the daemon.

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;

use crate::alert::mail::{RecipientLists, Recipients};
use crate::alert::rules::{Rule, RuleConfig, StructureRules};
use crate::alert::smtp::{Smtp, SmtpConfig};
use crate::analyze::AnalysisOptions;
use crate::cluster::frame::FrameOptions;
use crate::cluster::{CompareParams, FitParams, Layout, Surface};

/// Where the daemon and the CLI look for the configuration by default.
pub const DEFAULT_PATH: &str = "/etc/damwatch/damwatch.toml";

/// Where the database lives unless `[store] path` says otherwise.
pub const DEFAULT_STORE_PATH: &str = "/var/lib/damwatch/damwatch.db";

/// What to do about a configuration file that cannot be read.
fn read_advice(path: &Path, e: &std::io::Error) -> String {
    match e.kind() {
        std::io::ErrorKind::PermissionDenied => format!(
            " (the service reads it as the user damwatch: `sudo chown root:damwatch {0}` and \
             `sudo chmod 640 {0}`, or run the command with sudo)",
            path.display()
        ),
        std::io::ErrorKind::IsADirectory => {
            " (that is a folder: give the .toml file inside it)".to_string()
        }
        _ => String::new(),
    }
}

/// Why a structure's drop folder cannot be watched, with what to do; `None` when it can.
pub fn drop_folder_problem(st: &StructureConfig, config: &Path) -> Option<String> {
    let drop = st.drop.as_deref()?;
    let what = match std::fs::metadata(drop) {
        Ok(m) if m.is_dir() => return None,
        Ok(_) => "is not a folder",
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => "does not exist",
        Err(_) => "cannot be read",
    };
    Some(format!(
        "structure {}: the drop folder {} {what}: create it where the scanner software writes \
         (`sudo install -d -o damwatch -g damwatch {}`) or correct structure[{}].drop in {}",
        st.name,
        drop.display(),
        drop.display(),
        st.name,
        config.display()
    ))
}

/// The exit status of `damwatch run` when its configuration cannot be used (`EX_CONFIG` of
/// sysexits.h). `damwatch.service` names it in `RestartPreventExitStatus=`: restarting with
/// the same file would fail the same way, so the unit fails at once and
/// `damwatch-down.service` says why.
pub const EXIT_CONFIG: u8 = 78;

/// Why a configuration file is unusable.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file cannot be read.
    #[error("cannot read the configuration {}: {error}{}", path.display(), read_advice(path, error))]
    Read {
        /// The file.
        path: PathBuf,
        /// The underlying error (in the message, so not a `source`: it would print twice).
        error: std::io::Error,
    },
    /// The file is not valid TOML, or has an unknown key or a value of the wrong type.
    #[error("{}: {message}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message (it names the key, line and column).
        message: String,
    },
    /// A value is out of range or inconsistent.
    #[error("{}: {key}: {reason}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The key, e.g. `structure[dam-a].min_fill`.
        key: String,
        /// What is wrong, with the offending value.
        reason: String,
    },
}

// ---------------------------------------------------------------------------------------------
// Raw: exactly what the file says.

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawConfig {
    version: Option<i64>,
    store: Option<RawStore>,
    daemon: Option<RawDaemon>,
    smtp: Option<SmtpConfig>,
    #[serde(default)]
    structure: Vec<RawStructure>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStore {
    path: Option<PathBuf>,
    min_free_mb: Option<u64>,
    backup_every: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDaemon {
    settle: Option<String>,
    rescan_every: Option<String>,
    on_done: Option<String>,
    poll: Option<bool>,
    poll_every: Option<String>,
    stable_after: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStructure {
    name: Option<String>,
    drop: Option<PathBuf>,
    reference: Option<PathBuf>,
    surface: Option<String>,
    field_size: Option<toml::Value>,
    outward: Option<Vec<f64>>,
    min_fill: Option<f64>,
    min_coverage: Option<f64>,
    rms_max: Option<f64>,
    sor_k: Option<i64>,
    sor_std: Option<f64>,
    max_points_in_memory: Option<i64>,
    max_offset: Option<f64>,
    robust: Option<bool>,
    registration_gon: Option<f64>,
    registration_m: Option<f64>,
    expect_every: Option<String>,
    heartbeat_every: Option<String>,
    #[serde(default)]
    control_fields: Vec<String>,
    implausible_change: Option<String>,
    unusable_field: Option<String>,
    recipients: Option<Recipients>,
    #[serde(default)]
    rule: Vec<RuleConfig>,
}

// ---------------------------------------------------------------------------------------------
// Validated.

/// The validated configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// The file it was read from.
    pub source: PathBuf,
    /// `[store]`.
    pub store: StoreConfig,
    /// `[daemon]` (defaults when absent).
    pub daemon: DaemonConfig,
    /// `[smtp]`, if configured (validated; the password is read when the mailer is built).
    pub smtp: Option<Smtp>,
    /// `[[structure]]`, in file order.
    pub structures: Vec<StructureConfig>,
}

/// `[store]`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StoreConfig {
    /// The SQLite database file (resolved against the config file's directory).
    pub path: PathBuf,
    /// Free space below which the daemon raises `system:disk_low`, MiB (at least; it asks for
    /// more when 30 epochs at the database's mean growth need more). Default
    /// [`DEFAULT_MIN_FREE_MB`].
    pub min_free_mb: u64,
    /// How often a database backup (`damwatch backup`) is expected: the daemon raises
    /// `system:backup_stale` when the last one recorded is older than 1.5 × this. `None`: not
    /// checked.
    pub backup_every: Option<std::time::Duration>,
}

/// Default of `[store] min_free_mb`: 1 GiB.
pub const DEFAULT_MIN_FREE_MB: u64 = 1024;

/// What the daemon does with a processed file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum OnDone {
    /// Leave it in the drop folder.
    Keep,
    /// Move it to `archive/`.
    Archive,
}

/// `[daemon]`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DaemonConfig {
    /// A file's size and mtime must be stable this long before it is taken.
    pub settle: Duration,
    /// Full rescan of the drop folders, in case events were lost.
    pub rescan_every: Duration,
    /// Keep or archive processed files.
    pub on_done: OnDone,
    /// Poll the drop folders instead of using inotify (NFS/SMB mounts, where inotify does not
    /// see writes made by other hosts).
    pub poll: bool,
    /// How often the poll watcher looks (only with `poll = true`).
    pub poll_every: Duration,
    /// How long a start must keep running before the daemon emails that it runs again after
    /// earlier runs stopped uncleanly (see `store::runs`): a crash loop sends that email once,
    /// when it is over, not at every restart.
    pub stable_after: Duration,
}

impl Default for DaemonConfig {
    fn default() -> Self {
        Self {
            settle: Duration::from_secs(30),
            rescan_every: Duration::from_secs(600),
            on_done: OnDone::Keep,
            poll: false,
            poll_every: Duration::from_secs(10),
            stable_after: Duration::from_secs(120),
        }
    }
}

/// `[[structure]]`, validated.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StructureConfig {
    /// `[a-z0-9-]+`: used in paths and email subjects.
    pub name: String,
    /// The drop folder (required by the daemon, not by `ingest`).
    pub drop: Option<PathBuf>,
    /// A reference file to use instead of the first epoch that arrives.
    pub reference: Option<PathBuf>,
    /// Concrete or earth (selects the change-N formula).
    pub surface: Surface,
    /// Field size (du, dv), metres.
    pub field_size_m: [f64; 2],
    /// Approximate outward normal, world frame.
    pub outward: Option<[f64; 3]>,
    /// Minimum fill.
    pub min_fill: f64,
    /// Minimum share of occupied 4 × 4 sub-cells.
    pub min_coverage: f64,
    /// RMS above which SOR runs, metres.
    pub rms_max_m: f64,
    /// SOR neighbours.
    pub sor_k: usize,
    /// SOR threshold, standard deviations.
    pub sor_std: f64,
    /// Most points held in memory at once for a fit (see `FitParams::max_points_in_memory`).
    pub max_points_in_memory: u64,
    /// Crop: points farther than this from the reference plane are dropped, metres.
    pub max_offset_m: Option<f64>,
    /// Residual clipping (ALGORITHM.md step 4).
    pub robust: bool,
    /// Registration error between epochs, angular, gon (1σ).
    pub registration_gon: f64,
    /// Registration error between epochs, linear, metres (1σ).
    pub registration_m: f64,
    /// An epoch is overdue after this long without one.
    pub expect_every: Option<Duration>,
    /// A heartbeat email ("monitoring running") to every recipient at this interval, so that
    /// its absence shows a dead email path (see `alert::heartbeat`). `None`: none.
    pub heartbeat_every: Option<Duration>,
    /// Fields known to be stable (misregistration check).
    pub control_fields: Vec<String>,
    /// Level of the implausible-change alert (`implausible_change`; alarm by default).
    pub implausible_level: crate::alert::rules::Level,
    /// Level of the unusable-field alert (`unusable_field`; warning by default).
    pub unusable_level: crate::alert::rules::Level,
    /// Who gets which emails, as written.
    pub recipients: Recipients,
    /// The validated recipient lists (`None`: no address configured; alerts are recorded but
    /// not emailed).
    #[serde(skip)]
    pub recipient_lists: Option<RecipientLists>,
    /// Alert rules, as written (stored with the structure's configuration).
    pub rules: Vec<RuleConfig>,
    /// The validated rules, in file order.
    #[serde(skip)]
    pub alert_rules: Vec<Rule>,
}

impl StructureConfig {
    /// A structure with the defaults of every optional key (tests and tools).
    pub fn new(name: &str, surface: Surface, field_size_m: [f64; 2]) -> Self {
        Self {
            name: name.to_string(),
            drop: None,
            reference: None,
            surface,
            field_size_m,
            outward: None,
            min_fill: 0.75,
            min_coverage: 0.75,
            rms_max_m: default_rms_max(surface),
            sor_k: 20,
            sor_std: 2.0,
            max_points_in_memory: crate::cluster::fit::DEFAULT_MAX_POINTS_IN_MEMORY,
            max_offset_m: None,
            robust: true,
            registration_gon: 0.0,
            registration_m: 0.0,
            expect_every: None,
            heartbeat_every: None,
            control_fields: Vec::new(),
            implausible_level: crate::alert::rules::Level::Alarm,
            unusable_level: crate::alert::rules::Level::Warning,
            recipients: Recipients::default(),
            recipient_lists: None,
            rules: Vec::new(),
            alert_rules: Vec::new(),
        }
    }

    /// What the alert evaluation needs of this structure.
    pub fn structure_rules(&self) -> StructureRules {
        StructureRules {
            structure: self.name.clone(),
            rules: self.alert_rules.clone(),
            control_fields: self.control_fields.clone(),
            implausible_level: self.implausible_level,
            unusable_level: self.unusable_level,
            expect_every: self
                .expect_every
                .and_then(|d| chrono::TimeDelta::from_std(d).ok()),
        }
    }

    /// The algorithm's options for this structure.
    pub fn analysis_options(&self) -> AnalysisOptions {
        let mut layout = Layout::square(1.0);
        layout.field_size = self.field_size_m;
        layout.max_offset = self.max_offset_m;
        AnalysisOptions {
            frame: FrameOptions {
                outward: self.outward,
                max_offset: self.max_offset_m,
                origin: None,
            },
            layout,
            fit: FitParams {
                min_fill: self.min_fill,
                min_coverage: self.min_coverage,
                rms_max: self.rms_max_m,
                sor_k: self.sor_k,
                sor_std: self.sor_std,
                max_points_in_memory: self.max_points_in_memory,
                clip_rounds: if self.robust {
                    FitParams::default().clip_rounds
                } else {
                    0
                },
                ..FitParams::default()
            },
            compare: CompareParams {
                surface: self.surface,
                registration_angular_gon: self.registration_gon,
                registration_linear_m: self.registration_m,
                ..CompareParams::default()
            },
            c2c: true,
        }
    }
}

/// The RMS limit when `rms_max` is not configured (as `damwatch analyze`): 25 mm on concrete,
/// 10 cm on vegetated earth.
pub fn default_rms_max(surface: Surface) -> f64 {
    match surface {
        Surface::Concrete => 0.025,
        Surface::Earth => 0.10,
    }
}

/// Parses `500ms`, `30s`, `10m`, `2h`, `14d`, `1w` (a whole number and one unit): the alert
/// module's parser, so every duration in the file reads the same way.
pub use crate::alert::parse_duration;

/// The commented example configuration (`damwatch print-config`).
pub const EXAMPLE: &str = include_str!("../config/damwatch.example.toml");

/// The environment variable that names the configuration file.
pub const ENV_PATH: &str = "DAMWATCH_CONFIG";

/// Which file to read: `--config` when given, else `$DAMWATCH_CONFIG` when set and not empty,
/// else [`DEFAULT_PATH`]. The environment names the file only; it never overrides a key.
pub fn resolve_path(cli: Option<&Path>, env: Option<&std::ffi::OsStr>) -> PathBuf {
    match (cli, env) {
        (Some(p), _) => p.to_path_buf(),
        (None, Some(e)) if !e.is_empty() => PathBuf::from(e),
        _ => PathBuf::from(DEFAULT_PATH),
    }
}

/// The one line printed when no configuration file exists: where it looked.
pub fn not_found_message(path: &Path, cli: bool, env: bool) -> String {
    let how = if cli {
        "given with --config"
    } else if env {
        "from $DAMWATCH_CONFIG"
    } else {
        "the default; set --config or $DAMWATCH_CONFIG"
    };
    format!(
        "no configuration file at {} ({how}); `damwatch print-config` prints a commented example",
        path.display()
    )
}

/// True for `[a-z0-9-]+`.
pub fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-')
}

struct Checker<'a> {
    path: &'a Path,
    base: PathBuf,
}

impl Checker<'_> {
    fn err(&self, key: impl Into<String>, reason: impl Into<String>) -> ConfigError {
        ConfigError::Invalid {
            path: self.path.to_path_buf(),
            key: key.into(),
            reason: reason.into(),
        }
    }

    fn alert(&self, e: crate::alert::ConfigError) -> ConfigError {
        self.err(e.key, e.reason)
    }

    fn resolve(&self, p: &Path) -> PathBuf {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.base.join(p)
        }
    }

    fn in_range(&self, key: &str, v: f64, lo: f64, hi: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v >= lo && v <= hi {
            Ok(v)
        } else {
            Err(self.err(key, format!("must be between {lo} and {hi}, got {v}")))
        }
    }

    fn positive(&self, key: &str, v: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(self.err(key, format!("must be a positive number, got {v}")))
        }
    }

    fn duration(&self, key: &str, s: &str) -> Result<Duration, ConfigError> {
        parse_duration(s).map_err(|e| self.err(key, e))
    }
}

impl Config {
    /// Every recipient of every structure, each once, alarm lists first: the default of
    /// `test-email`, and the emails about the whole daemon (it stopped, it runs again).
    pub fn all_recipients(&self) -> Vec<lettre::message::Mailbox> {
        let lists: Vec<&RecipientLists> = self
            .structures
            .iter()
            .filter_map(|s| s.recipient_lists.as_ref())
            .collect();
        let mut seen = std::collections::BTreeSet::new();
        lists
            .iter()
            .flat_map(|l| &l.alarm)
            .chain(lists.iter().flat_map(|l| &l.warning))
            .filter(|m| seen.insert(m.email.to_string()))
            .cloned()
            .collect()
    }

    /// Reads and validates a configuration file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|error| ConfigError::Read {
            path: path.to_path_buf(),
            error,
        })?;
        Self::from_toml(&text, path)
    }

    /// Validates configuration text as if read from `path` (relative paths resolve against its
    /// directory).
    pub fn from_toml(text: &str, path: &Path) -> Result<Self, ConfigError> {
        // Passwords never go inline: say so precisely instead of "unknown field".
        if let Ok(table) = toml::from_str::<toml::Table>(text)
            && table.get("smtp").and_then(|s| s.get("password")).is_some()
        {
            return Err(ConfigError::Invalid {
                path: path.to_path_buf(),
                key: "smtp.password".into(),
                reason: "passwords are not accepted inline: put it in a file readable only by damwatch and set smtp.password_file (or use the systemd credential smtp-password)".into(),
            });
        }
        let raw: RawConfig = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            message: e.to_string().trim_end().to_string(),
        })?;
        Self::validate(raw, path)
    }

    fn validate(raw: RawConfig, path: &Path) -> Result<Self, ConfigError> {
        let base = path
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        let ck = Checker { path, base };
        match raw.version {
            Some(1) => {}
            Some(v) => {
                return Err(ck.err("version", format!("unsupported version {v}: expected 1")));
            }
            None => {
                return Err(ck.err("version", "missing: the file must start with `version = 1`"));
            }
        }
        let min_free_mb = raw
            .store
            .as_ref()
            .and_then(|s| s.min_free_mb)
            .unwrap_or(DEFAULT_MIN_FREE_MB);
        let backup_every = match raw.store.as_ref().and_then(|s| s.backup_every.as_deref()) {
            None => None,
            Some(e) => {
                let every = ck.duration("store.backup_every", e)?;
                if every.is_zero() {
                    return Err(ck.err("store.backup_every", "must be longer than 0 s"));
                }
                Some(every)
            }
        };
        let store = StoreConfig {
            path: raw
                .store
                .and_then(|s| s.path)
                .map(|p| ck.resolve(&p))
                .unwrap_or_else(|| PathBuf::from(DEFAULT_STORE_PATH)),
            min_free_mb,
            backup_every,
        };
        let daemon = match raw.daemon {
            None => DaemonConfig::default(),
            Some(d) => {
                let def = DaemonConfig::default();
                DaemonConfig {
                    settle: match d.settle {
                        Some(s) => ck.duration("daemon.settle", &s)?,
                        None => def.settle,
                    },
                    rescan_every: match d.rescan_every {
                        Some(s) => ck.duration("daemon.rescan_every", &s)?,
                        None => def.rescan_every,
                    },
                    poll: d.poll.unwrap_or(def.poll),
                    poll_every: match d.poll_every {
                        Some(s) => ck.duration("daemon.poll_every", &s)?,
                        None => def.poll_every,
                    },
                    stable_after: match d.stable_after {
                        Some(s) => ck.duration("daemon.stable_after", &s)?,
                        None => def.stable_after,
                    },
                    on_done: match d.on_done.as_deref() {
                        None | Some("keep") => OnDone::Keep,
                        Some("archive") => OnDone::Archive,
                        Some(o) => {
                            return Err(
                                ck.err("daemon.on_done", format!("{o:?}: use keep or archive"))
                            );
                        }
                    },
                }
            }
        };
        let smtp = match raw.smtp {
            None => None,
            Some(s) => {
                let mut v = s.validate("smtp").map_err(|e| ck.alert(e))?;
                // Paths relative to the config file, like every other path in it.
                v.outbox_dir = v.outbox_dir.map(|d| ck.resolve(&d));
                v.password_file = v.password_file.map(|d| ck.resolve(&d));
                v.ca_file = v.ca_file.map(|d| ck.resolve(&d));
                if let Some(fb) = v.fallback.as_deref_mut() {
                    fb.password_file = fb.password_file.take().map(|d| ck.resolve(&d));
                    fb.ca_file = fb.ca_file.take().map(|d| ck.resolve(&d));
                }
                Some(v)
            }
        };
        let mut structures: Vec<StructureConfig> = Vec::new();
        for (i, s) in raw.structure.into_iter().enumerate() {
            let st = validate_structure(&ck, i, s)?;
            if structures.iter().any(|o| o.name == st.name) {
                return Err(ck.err(
                    format!("structure[{}].name", st.name),
                    "the name is used by two structures",
                ));
            }
            if st.heartbeat_every.is_some() && smtp.is_none() {
                return Err(ck.err(
                    format!("structure[{}].heartbeat_every", st.name),
                    "a heartbeat is an email: add an [smtp] section",
                ));
            }
            structures.push(st);
        }
        Ok(Config {
            source: path.to_path_buf(),
            store,
            daemon,
            smtp,
            structures,
        })
    }

    /// The structure called `name`, or an error that lists the configured ones.
    pub fn structure(&self, name: &str) -> Result<&StructureConfig, ConfigError> {
        self.structures
            .iter()
            .find(|s| s.name == name)
            .ok_or_else(|| ConfigError::Invalid {
                path: self.source.clone(),
                key: "structure".into(),
                reason: format!(
                    "no structure is named {name:?} (configured: {})",
                    if self.structures.is_empty() {
                        "none".to_string()
                    } else {
                        self.structures
                            .iter()
                            .map(|s| s.name.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    }
                ),
            })
    }
}

fn validate_structure(
    ck: &Checker<'_>,
    index: usize,
    s: RawStructure,
) -> Result<StructureConfig, ConfigError> {
    let name = s
        .name
        .ok_or_else(|| ck.err(format!("structure[{index}].name"), "missing"))?;
    if !valid_name(&name) {
        return Err(ck.err(
            format!("structure[{index}].name"),
            format!("{name:?} must be lowercase letters, digits and '-' only"),
        ));
    }
    let key = |k: &str| format!("structure[{name}].{k}");
    let surface: Surface = match s.surface.as_deref() {
        None => return Err(ck.err(key("surface"), "missing: concrete or earth")),
        Some(x) => x.parse().map_err(|e: String| ck.err(key("surface"), e))?,
    };
    let field_size_m = match &s.field_size {
        None => {
            return Err(ck.err(key("field_size"), "missing: metres, e.g. 5.0 or [5.0, 5.0]"));
        }
        Some(v) => field_size(v).map_err(|e| ck.err(key("field_size"), e))?,
    };
    let outward = match s.outward {
        None => None,
        Some(v) => {
            let a: [f64; 3] = v.as_slice().try_into().map_err(|_| {
                ck.err(
                    key("outward"),
                    format!("expected [x, y, z], got {} numbers", v.len()),
                )
            })?;
            if !a.iter().all(|x| x.is_finite()) || a == [0.0; 3] {
                return Err(ck.err(key("outward"), "must be a finite, non-zero vector"));
            }
            Some(a)
        }
    };
    let mut st = StructureConfig::new(&name, surface, field_size_m);
    st.drop = s.drop.map(|p| ck.resolve(&p));
    st.reference = s.reference.map(|p| ck.resolve(&p));
    st.outward = outward;
    if let Some(v) = s.min_fill {
        st.min_fill = ck.in_range(&key("min_fill"), v, 0.0, 10.0)?;
    }
    if let Some(v) = s.min_coverage {
        st.min_coverage = ck.in_range(&key("min_coverage"), v, 0.0, 1.0)?;
    }
    if let Some(v) = s.rms_max {
        st.rms_max_m = ck.positive(&key("rms_max"), v)?;
    }
    if let Some(k) = s.sor_k {
        if !(1..=1000).contains(&k) {
            return Err(ck.err(key("sor_k"), format!("must be 1 to 1000, got {k}")));
        }
        st.sor_k = k as usize;
    }
    if let Some(v) = s.sor_std {
        st.sor_std = ck.positive(&key("sor_std"), v)?;
    }
    if let Some(n) = s.max_points_in_memory {
        if n < 1 {
            return Err(ck.err(
                key("max_points_in_memory"),
                format!("must be at least 1, got {n}"),
            ));
        }
        st.max_points_in_memory = n as u64;
    }
    if let Some(v) = s.max_offset {
        st.max_offset_m = Some(ck.positive(&key("max_offset"), v)?);
    }
    if let Some(r) = s.robust {
        st.robust = r;
    }
    if let Some(v) = s.registration_gon {
        st.registration_gon = ck.in_range(&key("registration_gon"), v, 0.0, 100.0)?;
    }
    if let Some(v) = s.registration_m {
        st.registration_m = ck.in_range(&key("registration_m"), v, 0.0, 100.0)?;
    }
    if let Some(e) = &s.expect_every {
        st.expect_every = Some(ck.duration(&key("expect_every"), e)?);
    }
    st.control_fields = s.control_fields;
    match s.implausible_change.as_deref() {
        None | Some("alarm") => {}
        Some("warning") => st.implausible_level = crate::alert::rules::Level::Warning,
        Some(other) => {
            return Err(ck.err(
                key("implausible_change"),
                format!("{other:?}: alarm or warning"),
            ));
        }
    }
    match s.unusable_field.as_deref() {
        None | Some("warning") => {}
        Some("alarm") => st.unusable_level = crate::alert::rules::Level::Alarm,
        Some(other) => {
            return Err(ck.err(
                key("unusable_field"),
                format!("{other:?}: alarm or warning"),
            ));
        }
    }
    if let Some(r) = s.recipients {
        if !(r.warning.is_empty() && r.alarm.is_empty()) {
            st.recipient_lists = Some(r.validate(&key("recipients")).map_err(|e| ck.alert(e))?);
        }
        st.recipients = r;
    }
    if let Some(e) = &s.heartbeat_every {
        let every = ck.duration(&key("heartbeat_every"), e)?;
        if every.is_zero() {
            return Err(ck.err(key("heartbeat_every"), "must be longer than 0 s"));
        }
        if st.recipient_lists.is_none() {
            return Err(ck.err(
                key("heartbeat_every"),
                "a heartbeat needs recipients: add structure.recipients",
            ));
        }
        if st.drop.is_none() {
            return Err(ck.err(
                key("heartbeat_every"),
                "the daemon sends heartbeats only for the structures it watches: add structure.drop",
            ));
        }
        st.heartbeat_every = Some(every);
    }
    st.alert_rules = crate::alert::rules::validate_rules(&s.rule, &format!("structure[{name}]"))
        .map_err(|e| ck.alert(e))?;
    st.rules = s.rule;
    Ok(st)
}

fn field_size(v: &toml::Value) -> Result<[f64; 2], String> {
    let num = |x: &toml::Value| -> Result<f64, String> {
        let f = match x {
            toml::Value::Float(f) => *f,
            toml::Value::Integer(i) => *i as f64,
            other => return Err(format!("{other} is not a number of metres")),
        };
        if f.is_finite() && f > 0.0 {
            Ok(f)
        } else {
            Err(format!("must be positive metres, got {f}"))
        }
    };
    match v {
        toml::Value::Array(a) if a.len() == 2 => Ok([num(&a[0])?, num(&a[1])?]),
        toml::Value::Array(a) => Err(format!("expected [du, dv], got {} values", a.len())),
        x => {
            let f = num(x)?;
            Ok([f, f])
        }
    }
}

impl Config {
    /// A human summary: what the daemon would watch and alert on.
    pub fn summary(&self) -> String {
        self.summary_noting(&[])
    }

    /// [`Config::summary`], with the structures in `unmonitored` (name, why) marked as not
    /// monitored at the start.
    pub fn summary_noting(&self, unmonitored: &[(String, String)]) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let d = &self.daemon;
        let _ = writeln!(s, "{}: valid", self.source.display());
        let _ = writeln!(
            s,
            "database: {}{}",
            self.store.path.display(),
            match self.store.backup_every {
                Some(e) =>
                    format!(", a backup expected every {e:?} (backup overdue after 1.5 times that)"),
                None => ", backups not checked (no store.backup_every)".to_string(),
            }
        );
        let _ = writeln!(
            s,
            "daemon: settle {:?}, rescan every {:?}, processed files: {}, watcher: {}",
            d.settle,
            d.rescan_every,
            match d.on_done {
                OnDone::Keep => "kept",
                OnDone::Archive => "moved to archive/",
            },
            if d.poll {
                format!("polling every {:?}", d.poll_every)
            } else {
                "inotify".to_string()
            }
        );
        match &self.smtp {
            None => {
                let _ = writeln!(s, "email: none configured (alerts are recorded, not sent)");
            }
            Some(m) => {
                let _ = match m.transport {
                    crate::alert::smtp::TransportKind::File => writeln!(
                        s,
                        "email: .eml files in {} from {}",
                        m.outbox_dir
                            .as_deref()
                            .map_or_else(String::new, |p| p.display().to_string()),
                        m.from
                    ),
                    crate::alert::smtp::TransportKind::Smtp => writeln!(
                        s,
                        "email: {}:{} ({:?}) from {}",
                        m.host, m.port, m.tls, m.from
                    ),
                };
            }
        }
        for st in &self.structures {
            let _ = writeln!(
                s,
                "structure {}: watching {}",
                st.name,
                st.drop.as_deref().map_or_else(
                    || "nothing (no drop folder)".to_string(),
                    |p| p.display().to_string()
                )
            );
            if let Some((_, why)) = unmonitored.iter().find(|(n, _)| *n == st.name) {
                let _ = writeln!(s, "  NOT MONITORED at the start: {why}");
            }
            if let Some(e) = st.expect_every {
                let _ = writeln!(
                    s,
                    "  overdue after {e:?} without an epoch{}",
                    if st.drop.is_some() {
                        ""
                    } else {
                        " (not checked: the daemon watches only structures with a drop folder)"
                    }
                );
            }
            if let Some(e) = st.heartbeat_every {
                let _ = writeln!(s, "  heartbeat email every {e:?}");
            }
            if !st.control_fields.is_empty() {
                let _ = writeln!(s, "  control fields: {}", st.control_fields.join(", "));
            }
            let _ = writeln!(
                s,
                "  implausible change (a field that fits well but moved beyond belief): {}",
                st.implausible_level.name()
            );
            let _ = writeln!(
                s,
                "  unusable field (usable before, now without usable data): {}",
                st.unusable_level.name()
            );
            for r in &st.alert_rules {
                let _ = writeln!(
                    s,
                    "  rule {}: {} {} above {} (clear below {}), persistence {}{}",
                    r.id,
                    r.level.name(),
                    r.metric,
                    r.above,
                    r.clear_below,
                    r.persistence,
                    if r.require_significant {
                        ", significant only"
                    } else {
                        ""
                    }
                );
            }
            match &st.recipient_lists {
                None => {
                    let _ = writeln!(s, "  no recipients: alerts are recorded, not emailed");
                }
                Some(l) => {
                    let j = |v: &[lettre::message::Mailbox]| {
                        v.iter()
                            .map(|m| m.to_string())
                            .collect::<Vec<_>>()
                            .join(", ")
                    };
                    let _ = writeln!(s, "  warnings to {}", j(&l.warning));
                    let _ = writeln!(s, "  alarms to {}", j(&l.alarm));
                }
            }
        }
        s
    }
}

/// Why a structure's configured reference cannot be taken now (missing, not a file, not
/// readable), with what to do; `None` when it can be opened, or none is configured. Whether its
/// content is a good scan shows only when the daemon reads it.
pub fn reference_problem(st: &StructureConfig, config: &Path) -> Option<String> {
    let r = st.reference.as_deref()?;
    let what = match std::fs::metadata(r) {
        Ok(m) if !m.is_file() => "is not a file".to_string(),
        Ok(_) => match std::fs::File::open(r) {
            Ok(_) => return None,
            Err(e) => format!("cannot be read: {e}"),
        },
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => "does not exist".to_string(),
        Err(e) => format!("cannot be read: {e}"),
    };
    Some(format!(
        "structure {}: the configured reference {} {what}: correct or remove \
         structure[{}].reference in {}",
        st.name,
        r.display(),
        st.name,
        config.display()
    ))
}

/// `damwatch check-config`: validates the file and prints [`Config::summary`], as the daemon
/// would start with it. A structure the daemon would not monitor at its start (its drop folder
/// missing; its configured reference missing or unreadable while the database has no
/// reference for it) is a warning: the daemon starts with the other structures and looks for
/// it again at every rescan. Only when no structure could be monitored would the daemon not
/// start, and the check fails.
pub fn check_config(path: &Path) -> anyhow::Result<()> {
    let c = Config::load(path)?;
    // Whether a reference is taken already (then the file is not read again), from the
    // database, read-only; unknown when it cannot be read.
    let taken = crate::store::report::block_on(
        crate::store::structures::with_reference_read_only(&c.store.path),
    )?;
    let watched: Vec<&StructureConfig> = c.structures.iter().filter(|s| s.drop.is_some()).collect();
    let mut unmonitored: Vec<(String, String)> = Vec::new();
    for st in &watched {
        let mut why: Vec<String> = drop_folder_problem(st, path).into_iter().collect();
        let reference = match &taken {
            Ok(names) if names.contains(&st.name) => None,
            Ok(_) => reference_problem(st, path),
            Err(e) => reference_problem(st, path)
                .map(|p| format!("{p} (unless the database has its reference already: {e})")),
        };
        why.extend(reference);
        if !why.is_empty() {
            unmonitored.push((st.name.clone(), why.join("; ")));
        }
    }
    if !watched.is_empty() && unmonitored.len() == watched.len() {
        anyhow::bail!(
            "{}\n(the file itself is valid, but the daemon would not start: no structure could \
             be monitored)",
            unmonitored
                .iter()
                .map(|(_, p)| p.as_str())
                .collect::<Vec<_>>()
                .join("\n")
        );
    }
    for (name, why) in &unmonitored {
        eprintln!(
            "warning: {why}\n  the daemon starts with the other structures, but does not \
             monitor {name} until this is corrected (it looks again at every rescan)"
        );
    }
    crate::print_out(&c.summary_noting(&unmonitored))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::alert::rules::Level;

    fn load(text: &str) -> Result<Config, ConfigError> {
        Config::from_toml(text, Path::new("/etc/damwatch/test.toml"))
    }

    const FULL: &str = r#"
version = 1
[store]
path = "damwatch.db"
[daemon]
settle = "30s"
rescan_every = "10m"
on_done = "archive"
[smtp]
host = "mail.example.org"
port = 587
tls = "starttls"
username = "damwatch"
password_file = "/etc/damwatch/smtp-password"
from = "damwatch <damwatch@dam.example.org>"
transport = "smtp"
[[structure]]
name = "klimkowka-downstream"
drop = "/srv/damwatch/drop/klimkowka-downstream"
surface = "earth"
field_size = [5.0, 5.0]
outward = [0.0, 0.99, -0.05]
min_fill = 0.75
rms_max = 0.10
expect_every = "14d"
control_fields = ["000_000"]
  [structure.recipients]
  warning = ["engineer@dam.example.org"]
  alarm = ["engineer@dam.example.org", "safety@dam.example.org"]
  [[structure.rule]]
  metric = "change_n"
  level = "warning"
  above = 0.03
  clear_below = 0.025
  persistence = 2
  require_significant = true
  [[structure.rule]]
  metric = "trend:angle"
  level = "alarm"
  above = 0.10
  max_p = 0.05
  min_epochs = 6
"#;

    #[test]
    fn the_design_example_validates() {
        let c = load(FULL).unwrap();
        assert_eq!(c.store.path, PathBuf::from("/etc/damwatch/damwatch.db"));
        assert_eq!(c.daemon.settle, Duration::from_secs(30));
        assert_eq!(c.daemon.on_done, OnDone::Archive);
        let s = &c.structures[0];
        assert_eq!(s.surface, Surface::Earth);
        assert_eq!(s.field_size_m, [5.0, 5.0]);
        assert_eq!(s.expect_every, Some(Duration::from_secs(14 * 86_400)));
        assert_eq!(s.rules.len(), 2);
        assert_eq!(s.alert_rules[1].metric.to_string(), "trend:angle");
        assert_eq!(s.alert_rules[1].min_epochs, 6);
        assert_eq!(s.alert_rules[0].persistence, 2);
        assert_eq!(s.recipients.alarm.len(), 2);
        assert!(c.smtp.is_some());
    }

    #[test]
    fn store_backup_every_is_a_positive_duration() {
        let text = |line: &str| {
            format!(
                "version = 1\n[store]\npath = \"d.db\"\n{line}[[structure]]\nname = \"a\"\nsurface = \"concrete\"\nfield_size = 2\n"
            )
        };
        let none = load(&text("")).unwrap();
        assert_eq!(none.store.backup_every, None);
        assert!(
            none.summary().contains("backups not checked"),
            "{}",
            none.summary()
        );
        let daily = load(&text("backup_every = \"1d\"\n")).unwrap();
        assert_eq!(daily.store.backup_every, Some(Duration::from_secs(86_400)));
        assert!(
            daily.summary().contains("a backup expected every"),
            "{}",
            daily.summary()
        );
        for (value, why) in [("0s", "longer than 0"), ("daily", "store.backup_every")] {
            let e = load(&text(&format!("backup_every = \"{value}\"\n")))
                .unwrap_err()
                .to_string();
            assert!(
                e.contains(why) && e.contains("backup_every"),
                "{value}: {e}"
            );
        }
    }

    #[test]
    fn heartbeat_every_needs_smtp_recipients_and_a_positive_interval() {
        let recipients = "[structure.recipients]\nwarning = [\"eng@dam.example.org\"]\n";
        let smtp = "[smtp]\nfrom = \"damwatch@dam.example.org\"\ntransport = \"file\"\noutbox_dir = \"outbox\"\n";
        let base = format!(
            "version = 1\n{smtp}[[structure]]\nname = \"a\"\nsurface = \"concrete\"\nfield_size = 2\ndrop = \"drop/a\"\n"
        );
        let ok = load(&format!("{base}heartbeat_every = \"7d\"\n{recipients}")).unwrap();
        assert_eq!(
            ok.structures[0].heartbeat_every,
            Some(Duration::from_secs(7 * 86_400))
        );
        assert!(
            ok.summary().contains("heartbeat email every"),
            "{}",
            ok.summary()
        );
        // Absent: none.
        assert_eq!(load(&base).unwrap().structures[0].heartbeat_every, None);
        for (value, why) in [
            ("0s", "longer than 0"),
            ("soon", "structure[a].heartbeat_every"),
        ] {
            let e = load(&format!(
                "{base}heartbeat_every = \"{value}\"\n{recipients}"
            ))
            .unwrap_err()
            .to_string();
            assert!(
                e.contains(why) && e.contains("heartbeat_every"),
                "{value}: {e}"
            );
        }
        let e = load(&format!("{base}heartbeat_every = \"7d\"\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("needs recipients"), "{e}");
        // Without a drop folder the daemon does not watch the structure: it would never be sent.
        let e = load(&format!(
            "{}heartbeat_every = \"7d\"\n{recipients}",
            base.replace("drop = \"drop/a\"\n", "")
        ))
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("structure[a].heartbeat_every") && e.contains("add structure.drop"),
            "{e}"
        );
        // Without [smtp] it could never be sent.
        let e = load(&format!(
            "version = 1\n[[structure]]\nname = \"a\"\nsurface = \"concrete\"\nfield_size = 2\ndrop = \"drop/a\"\nheartbeat_every = \"7d\"\n{recipients}"
        ))
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("structure[a].heartbeat_every") && e.contains("[smtp]"),
            "{e}"
        );
    }

    #[test]
    fn the_data_quality_levels_are_alarm_or_warning() {
        let text = |line: &str| {
            format!(
                "version = 1\n[[structure]]\nname = \"a\"\nsurface = \"concrete\"\nfield_size = 2\n{line}"
            )
        };
        let s = &load(&text("")).unwrap().structures[0];
        assert_eq!(
            (s.implausible_level, s.unusable_level),
            (Level::Alarm, Level::Warning),
            "the defaults"
        );
        let s = &load(&text(
            "unusable_field = \"alarm\"\nimplausible_change = \"warning\"\n",
        ))
        .unwrap()
        .structures[0];
        assert_eq!(
            (s.implausible_level, s.unusable_level),
            (Level::Warning, Level::Alarm)
        );
        let rules = s.structure_rules();
        assert_eq!(
            (rules.implausible_level, rules.unusable_level),
            (Level::Warning, Level::Alarm),
            "passed on to the alert evaluation"
        );
        for key in ["unusable_field", "implausible_change"] {
            let e = load(&text(&format!("{key} = \"page\"\n")))
                .unwrap_err()
                .to_string();
            assert!(
                e.contains(&format!("structure[a].{key}")) && e.contains("alarm or warning"),
                "{e}"
            );
        }
    }

    #[test]
    fn errors_name_the_file_and_key() {
        let e = load("version = 1\n[[structure]]\nname = \"a\"\nsurface = \"concrete\"\nfield_size = 2\nmin_fill = -1\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("test.toml") && e.contains("structure[a].min_fill"),
            "{e}"
        );
        let e = load("version = 1\n[[structure]]\nname = \"a\"\nsurface = \"concrete\"\nfield_size = 2\nmax_points_in_memory = 0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("structure[a].max_points_in_memory"), "{e}");
        let ok = load("version = 1\n[[structure]]\nname = \"a\"\nsurface = \"concrete\"\nfield_size = 2\nmax_points_in_memory = 5000000\n")
            .unwrap();
        assert_eq!(
            ok.structures[0].analysis_options().fit.max_points_in_memory,
            5_000_000
        );
        let e = load("version = 1\n[[structure]]\nname = \"Dam A\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("structure[0].name"), "{e}");
        let e = load("version = 1\n[[structure]]\nname = \"a\"\nsurface = \"concrete\"\nfield_size = 2\nfeild = 3\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("test.toml") && e.contains("feild"), "{e}");
        let e = load("version = 2\n").unwrap_err().to_string();
        assert!(e.contains("version"), "{e}");
        let e = load("version = 1\n[smtp]\nfrom = \"a@b\"\npassword = \"x\"\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("smtp.password") && e.contains("password_file"),
            "{e}"
        );
        let e = load("version = 1\n[[structure]]\nname = \"a\"\nsurface = \"concrete\"\nfield_size = 2\n[[structure.rule]]\nmetric = \"change_m\"\nlevel = \"warning\"\nabove = 1\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("structure[a].rule[0].metric"), "{e}");
        let e = load("version = 1\n[daemon]\nsettle = \"3 parsecs\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("daemon.settle"), "{e}");
    }

    #[test]
    fn field_size_number_or_pair() {
        let c = load("version = 1\n[[structure]]\nname = \"a\"\nsurface = \"concrete\"\nfield_size = 2\n[[structure]]\nname = \"b\"\nsurface = \"concrete\"\nfield_size = [2, 3.5]\n").unwrap();
        assert_eq!(c.structures[0].field_size_m, [2.0, 2.0]);
        assert_eq!(c.structures[1].field_size_m, [2.0, 3.5]);
        assert_eq!(c.structures[0].rms_max_m, 0.025);
        let e = load("version = 1\n[[structure]]\nname = \"a\"\nsurface = \"concrete\"\nfield_size = [1, 2, 3]\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("structure[a].field_size"), "{e}");
    }

    #[test]
    fn durations() {
        assert_eq!(parse_duration("30s"), Ok(Duration::from_secs(30)));
        assert_eq!(parse_duration("2h"), Ok(Duration::from_secs(7200)));
        assert!(parse_duration("30").is_err());
        assert!(parse_duration("3x").is_err());
        assert!(parse_duration("99999999999999999999w").is_err());
        assert_eq!(parse_duration("200ms"), Ok(Duration::from_millis(200)));
    }

    #[test]
    fn the_path_comes_from_the_flag_then_the_environment_then_the_default() {
        use std::ffi::OsStr;
        let flag = Path::new("/tmp/a.toml");
        assert_eq!(
            resolve_path(Some(flag), Some(OsStr::new("/tmp/b.toml"))),
            flag
        );
        assert_eq!(
            resolve_path(None, Some(OsStr::new("/tmp/b.toml"))),
            PathBuf::from("/tmp/b.toml")
        );
        // An empty variable is treated as unset (systemd's `Environment=DAMWATCH_CONFIG=`).
        assert_eq!(
            resolve_path(None, Some(OsStr::new(""))),
            PathBuf::from(DEFAULT_PATH)
        );
        assert_eq!(resolve_path(None, None), PathBuf::from(DEFAULT_PATH));
        let m = not_found_message(Path::new("/nowhere/x.toml"), false, true);
        assert!(
            m.contains("/nowhere/x.toml") && m.contains("DAMWATCH_CONFIG") && !m.contains('\n')
        );
    }

    #[test]
    fn the_example_file_parses_and_validates() {
        let c = Config::from_toml(EXAMPLE, Path::new("/etc/damwatch/damwatch.toml")).unwrap();
        assert!(c.smtp.is_some());
        assert!(!c.structures.is_empty());
        let s = &c.structures[0];
        assert!(!s.alert_rules.is_empty());
        assert!(s.recipient_lists.is_some());
        assert!(s.expect_every.is_some());
        assert!(!s.control_fields.is_empty());
    }

    #[test]
    fn a_fallback_relay_is_validated_like_the_first_and_its_paths_resolve() {
        let base = "version = 1\n[smtp]\nfrom = \"damwatch@dam.example.org\"\nhost = \"mail.example.org\"\n";
        let c = load(&format!(
            "{base}[smtp.fallback]\nhost = \"smtp.other.example\"\ntls = \"tls\"\n\
             username = \"dam\"\npassword_file = \"fallback-password\"\n"
        ))
        .unwrap();
        let fb = c.smtp.unwrap().fallback.unwrap();
        assert_eq!((fb.host.as_str(), fb.port), ("smtp.other.example", 465));
        assert_eq!(
            fb.password_file.as_deref(),
            Some(Path::new("/etc/damwatch/fallback-password"))
        );
        assert_eq!(fb.from.email.to_string(), "damwatch@dam.example.org");
        for (fallback, want) in [
            (
                "host = \"smtp.other.example\"\nusername = \"dam\"\n",
                "smtp.fallback.password_file",
            ),
            ("host = \"mail.example.org\"\n", "the first relay itself"),
            ("port = 25\n", "smtp.fallback.host"),
            ("host = \"x\"\nfrom = \"a@b\"\n", "unknown field"),
            (
                "host = \"smtp.other.example\"\ntls = \"none\"\n",
                "smtp.fallback.tls",
            ),
        ] {
            let e = load(&format!("{base}[smtp.fallback]\n{fallback}"))
                .unwrap_err()
                .to_string();
            assert!(e.contains(want), "{fallback:?}: {e}");
        }
        let e = load(
            "version = 1\n[smtp]\nfrom = \"a@b.example\"\ntransport = \"file\"\n\
             outbox_dir = \"o\"\n[smtp.fallback]\nhost = \"x\"\n",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("transport = \"smtp\""), "{e}");
    }
}
