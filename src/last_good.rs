//! The configuration the daemon last started with, for when the configuration cannot be used.
//!
//! A configuration file that cannot be read or does not validate (an edit with a typo, a file
//! removed, wrong permissions) stops the daemon at its next start. The email that says the
//! daemon stopped (`damwatch notify-down`) needs the mail server and the recipients, which are
//! in that same file, and `damwatch status --check` needs the database's path from it. Without
//! a fallback, the one failure an engineer causes most easily would be the one nobody hears of.
//!
//! So each time the daemon is ready (the configuration validated, the drop folders watched,
//! the database migrated: the moment `READY=1` goes to systemd) it saves the text it started
//! with as [`FILE_NAME`], with the original path and the time in two comment lines at the top:
//!
//! ```text
//! # damwatch: the configuration the daemon last started with (written at every start; read
//! # when the configuration cannot be used). Do not edit: edit the source file.
//! # source: /etc/damwatch/damwatch.toml
//! # saved: 2026-12-13T08:00:00Z
//! version = 1
//! ...
//! ```
//!
//! It is written to `$STATE_DIRECTORY` (systemd sets it to `/var/lib/damwatch` for both
//! `damwatch.service` and `damwatch-down.service`), else beside the database. It is read from
//! `$STATE_DIRECTORY`, else [`DEFAULT_STATE_DIR`] (the packaged layout). Relative paths in it
//! resolve against the source file's folder, as in the source. The file holds no secret: the
//! configuration refuses an inline password.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use chrono::{DateTime, Utc};

use crate::config::Config;

/// The saved copy's file name.
pub const FILE_NAME: &str = "last-good-config.toml";

/// Where the copy is looked for without `$STATE_DIRECTORY`: the packaged state folder.
pub const DEFAULT_STATE_DIR: &str = "/var/lib/damwatch";

const HEAD: &str = "# damwatch: the configuration the daemon last started with (written at every start; read\n\
                    # when the configuration cannot be used). Do not edit: edit the source file.\n";

/// `$STATE_DIRECTORY` (its first folder: systemd joins several with `:`), when set.
fn state_directory() -> Option<PathBuf> {
    let v = std::env::var_os("STATE_DIRECTORY")?;
    let first = v.to_string_lossy().split(':').next()?.trim().to_string();
    (!first.is_empty()).then(|| PathBuf::from(first))
}

/// The folder the daemon saves the copy in: `$STATE_DIRECTORY`, else the database's folder.
pub fn save_dir(cfg: &Config) -> PathBuf {
    state_directory().unwrap_or_else(|| {
        cfg.store
            .path
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .map_or_else(|| PathBuf::from("."), Path::to_path_buf)
    })
}

/// The folder the copy is read from: `$STATE_DIRECTORY`, else [`DEFAULT_STATE_DIR`].
pub fn read_dir() -> PathBuf {
    state_directory().unwrap_or_else(|| PathBuf::from(DEFAULT_STATE_DIR))
}

/// Saves `cfg`'s file as the last good configuration in `dir`, if the file still holds what
/// `cfg` was read from (an engineer may be editing it while the daemon starts: a text the
/// daemon did not validate is never saved). Written to a temporary file, flushed to disk and
/// renamed over the old copy, so a crash leaves the old copy or the new one, never half of
/// one. Returns the copy's path.
pub fn save(dir: &Path, cfg: &Config, now: DateTime<Utc>) -> Result<PathBuf, String> {
    let source = &cfg.source;
    let text = std::fs::read_to_string(source)
        .map_err(|e| format!("cannot read {} again: {e}", source.display()))?;
    match Config::from_toml(&text, source) {
        Ok(again) if again == *cfg => {}
        _ => {
            return Err(format!(
                "{} changed since the daemon read it: the copy is kept as it was",
                source.display()
            ));
        }
    }
    // Absolute, so that the copy's relative paths resolve the same from any working folder.
    let absolute = std::path::absolute(source)
        .map_err(|e| format!("cannot make {} absolute: {e}", source.display()))?;
    let source_line = absolute.to_string_lossy();
    if source_line.contains('\n') {
        return Err(format!("{}: a path with a line break", source.display()));
    }
    let body = format!(
        "{HEAD}# source: {source_line}\n# saved: {}\n{text}",
        now.format("%Y-%m-%dT%H:%M:%SZ")
    );
    let path = dir.join(FILE_NAME);
    let tmp = dir.join(format!(".{FILE_NAME}.tmp"));
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(body.as_bytes())?;
        f.sync_all()?;
        drop(f);
        std::fs::rename(&tmp, &path)?;
        // The rename itself reaches the disk with the folder's flush.
        std::fs::File::open(dir)?.sync_all()
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        format!("cannot write {}: {e}", path.display())
    })?;
    Ok(path)
}

/// The last good configuration, read back.
#[derive(Debug, Clone)]
pub struct LastGood {
    /// The configuration, validated as if read from its source path.
    pub config: Config,
    /// The copy's file.
    pub file: PathBuf,
    /// When the daemon saved it (`2026-12-13T08:00:00Z`).
    pub saved_at: String,
}

/// Reads the copy in `dir`: `Ok(None)` when there is none, `Err` (with the reason) when there
/// is one that cannot be used.
pub fn load(dir: &Path) -> Result<Option<LastGood>, String> {
    let file = dir.join(FILE_NAME);
    let text = match std::fs::read_to_string(&file) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(format!("cannot read {}: {e}", file.display())),
    };
    let field = |name: &str| {
        text.lines()
            .take(8)
            .find_map(|l| l.strip_prefix(&format!("# {name}: ")))
            .map(str::to_string)
            .ok_or_else(|| format!("{}: no `# {name}:` line", file.display()))
    };
    let source = PathBuf::from(field("source")?);
    let saved_at = field("saved")?;
    let config = Config::from_toml(&text, &source).map_err(|e| {
        format!(
            "{} (the copy of {}) cannot be used: {e}",
            file.display(),
            source.display()
        )
    })?;
    Ok(Some(LastGood {
        config,
        file,
        saved_at,
    }))
}

/// The configuration at `path`, or, when it cannot be used, the last good one with the
/// error: what `notify-down` and `status --check` work with. `Err` when neither can be used
/// (the message gives both reasons).
pub fn config_or_last_good(
    path: &Path,
) -> Result<(Config, Option<(crate::config::ConfigError, LastGood)>), String> {
    let error = match Config::load(path) {
        Ok(c) => return Ok((c, None)),
        Err(e) => e,
    };
    let dir = read_dir();
    match load(&dir) {
        Ok(Some(lg)) => Ok((lg.config.clone(), Some((error, lg)))),
        Ok(None) => Err(format!(
            "{error}; and no configuration the daemon last started with was found ({})",
            dir.join(FILE_NAME).display()
        )),
        Err(e) => Err(format!("{error}; and {e}")),
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    const TEXT: &str = "version = 1\n[store]\npath = \"db/damwatch.db\"\n[[structure]]\n\
                        name = \"w\"\nsurface = \"concrete\"\nfield_size = 1\n";

    #[test]
    fn a_saved_copy_reads_back_as_the_same_configuration_with_paths_of_the_source() {
        let dir = tempfile::tempdir().unwrap();
        let etc = dir.path().join("etc");
        std::fs::create_dir(&etc).unwrap();
        let source = etc.join("damwatch.toml");
        std::fs::write(&source, TEXT).unwrap();
        let cfg = Config::load(&source).unwrap();
        let now = DateTime::parse_from_rfc3339("2026-12-13T08:00:00Z")
            .unwrap()
            .with_timezone(&Utc);
        let saved = save(dir.path(), &cfg, now).unwrap();
        assert_eq!(saved, dir.path().join(FILE_NAME));
        let lg = load(dir.path()).unwrap().unwrap();
        // Equal, including store.path resolved against etc/, not against the copy's folder.
        assert_eq!(lg.config, cfg);
        assert_eq!(lg.config.store.path, etc.join("db/damwatch.db"));
        assert_eq!(lg.saved_at, "2026-12-13T08:00:00Z");

        // An edit after the daemon read the file is not saved over the copy.
        std::fs::write(&source, TEXT.replace("field_size = 1", "field_size = 2")).unwrap();
        let err = save(dir.path(), &cfg, now).unwrap_err();
        assert!(err.contains("changed since the daemon read it"), "{err}");
        assert_eq!(load(dir.path()).unwrap().unwrap().config, cfg);
    }

    #[test]
    fn no_copy_is_none_and_a_damaged_copy_says_why() {
        let dir = tempfile::tempdir().unwrap();
        assert!(load(dir.path()).unwrap().is_none());
        std::fs::write(dir.path().join(FILE_NAME), TEXT).unwrap();
        let err = load(dir.path()).unwrap_err();
        assert!(err.contains("no `# source:` line"), "{err}");
        std::fs::write(
            dir.path().join(FILE_NAME),
            "# source: /etc/damwatch/damwatch.toml\n# saved: x\nversion = 7\n",
        )
        .unwrap();
        let err = load(dir.path()).unwrap_err();
        assert!(
            err.contains("cannot be used") && err.contains("unsupported version 7"),
            "{err}"
        );
    }
}
