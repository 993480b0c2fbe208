//! Which files in a drop folder are complete epochs.
//!
//! In: the drop folder, file-system events (as hints: never parsed on Create) and the clock.
//! Out: paths of complete files, each once per (size, mtime). A file is complete when it
//! appeared by a rename into the folder, or a sidecar `NAME.done` exists, or its size and mtime
//! have been stable for `settle`. Names starting with `.` or ending in `.part`, `.tmp`,
//! `.crdownload`, and the sidecars (`*.json`, `*.done`, `*.error.txt`) are never epochs.
//! Symlinks are not followed (a link could lead out of the drop folder).

use std::collections::HashMap;
use std::os::unix::ffi::OsStrExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

/// True when `name` can be an epoch file (not hidden, not partial, not a sidecar).
pub fn is_candidate_name(name: &str) -> bool {
    let lower = name.to_ascii_lowercase();
    !(name.starts_with('.')
        || [
            ".part",
            ".tmp",
            ".crdownload",
            ".json",
            ".done",
            ".error.txt",
        ]
        .iter()
        .any(|s| lower.ends_with(s)))
}

/// The regular files (no symlinks, no folders) of `dir` that can be epochs, sorted by name.
pub fn scan(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir)? {
        let entry = entry?;
        // `file_type` of a DirEntry does not follow symlinks.
        let Ok(ft) = entry.file_type() else { continue };
        if !ft.is_file() {
            continue;
        }
        // A name that is not UTF-8 (a scan named in a legacy code page on a network share) is
        // judged by its readable part: skipped silently, it would never become an epoch.
        if is_candidate_name(&entry.file_name().to_string_lossy()) {
            out.push(entry.path());
        }
    }
    out.sort();
    Ok(out)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Stamp {
    size: u64,
    mtime: Option<SystemTime>,
    /// A file renamed into the place of one of the same size and mtime is another file.
    inode: u64,
}

fn stamp(path: &Path) -> Option<Stamp> {
    use std::os::unix::fs::MetadataExt as _;
    let m = std::fs::symlink_metadata(path).ok()?;
    if !m.file_type().is_file() {
        return None;
    }
    Some(Stamp {
        size: m.len(),
        mtime: m.modified().ok(),
        inode: m.ino(),
    })
}

#[derive(Debug)]
struct Watched {
    stamp: Stamp,
    stable_since: Instant,
    renamed: bool,
}

/// Tracks candidate files until they are complete.
#[derive(Debug, Default)]
pub struct Settler {
    settle: Duration,
    watched: HashMap<PathBuf, Watched>,
    /// Files already handed out, with the stamp they had (a changed file is handed out again;
    /// the store's hash check makes that harmless).
    taken: HashMap<PathBuf, Stamp>,
}

impl Settler {
    /// A settler that waits `settle` for a stable size and mtime.
    pub fn new(settle: Duration) -> Self {
        Self {
            settle,
            ..Self::default()
        }
    }

    /// Notes a file seen by a scan or an event; `renamed` when it appeared by a rename.
    pub fn saw(&mut self, path: &Path, renamed: bool, now: Instant) {
        let Some(name) = path.file_name().map(|n| n.to_string_lossy()) else {
            return;
        };
        if !is_candidate_name(&name) {
            // `NAME.done` makes NAME ready: look at NAME again.
            if let Some(base) = path
                .file_name()
                .and_then(|n| n.as_bytes().strip_suffix(b".done"))
            {
                let target = path.with_file_name(std::ffi::OsStr::from_bytes(base));
                self.saw(&target, false, now);
            }
            return;
        }
        let Some(st) = stamp(path) else {
            self.watched.remove(path);
            return;
        };
        if self.taken.get(path) == Some(&st) {
            return;
        }
        match self.watched.get_mut(path) {
            Some(w) => {
                if w.stamp != st {
                    w.stamp = st;
                    w.stable_since = now;
                }
                w.renamed |= renamed;
            }
            None => {
                self.watched.insert(
                    path.to_path_buf(),
                    Watched {
                        stamp: st,
                        stable_since: now,
                        renamed,
                    },
                );
            }
        }
    }

    /// The files complete at `now`, in name order; each is handed out once per stamp.
    pub fn ready(&mut self, now: Instant) -> Vec<PathBuf> {
        let mut out = Vec::new();
        let paths: Vec<PathBuf> = self.watched.keys().cloned().collect();
        for p in paths {
            let Some(st) = stamp(&p) else {
                self.watched.remove(&p);
                continue;
            };
            let Some(w) = self.watched.get_mut(&p) else {
                continue;
            };
            if w.stamp != st {
                // Still being written.
                w.stamp = st;
                w.stable_since = now;
                w.renamed = false;
                continue;
            }
            let done_marker = {
                let mut d = p.as_os_str().to_owned();
                d.push(".done");
                PathBuf::from(d).is_file()
            };
            if w.renamed || done_marker || now.duration_since(w.stable_since) >= self.settle {
                self.watched.remove(&p);
                self.taken.insert(p.clone(), st);
                out.push(p);
            }
        }
        out.sort();
        out
    }

    /// Forgets a file (moved away), so a new file of the same name is taken again.
    pub fn forget(&mut self, path: &Path) {
        self.taken.remove(path);
        self.watched.remove(path);
    }

    /// True when nothing is waiting to settle.
    pub fn is_idle(&self) -> bool {
        self.watched.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn partial_hidden_and_sidecar_names_are_not_epochs() {
        for bad in [
            ".x.las",
            "a.las.part",
            "a.TMP",
            "a.crdownload",
            "a.las.json",
            "a.las.done",
            "a.las.error.txt",
        ] {
            assert!(!is_candidate_name(bad), "{bad}");
        }
        for good in ["a.las", "2026-12-12T08-00.laz", "scan.xyz"] {
            assert!(is_candidate_name(good), "{good}");
        }
    }

    #[test]
    fn a_name_that_is_not_utf8_is_still_an_epoch() {
        use std::os::unix::ffi::OsStrExt;
        let dir = tempfile::tempdir().unwrap();
        // "zapora_p\xf3\xb3noc.las": ó and ł in ISO 8859-2, invalid as UTF-8.
        let name = std::ffi::OsStr::from_bytes(b"zapora_p\xf3\xb3noc.las");
        let p = dir.path().join(name);
        std::fs::write(&p, b"1 2 3\n").unwrap();
        // The same bytes ending in a partial suffix stay ignored.
        let part = dir
            .path()
            .join(std::ffi::OsStr::from_bytes(b"zapora_p\xf3\xb3noc.las.part"));
        std::fs::write(&part, b"1 2 3\n").unwrap();
        assert_eq!(scan(dir.path()).unwrap(), vec![p.clone()]);
        // Its `.done` marker (same bytes plus `.done`) makes it ready at once.
        let mut s = Settler::new(Duration::from_secs(3600));
        let t0 = Instant::now();
        s.saw(&p, false, t0);
        s.saw(&part, true, t0);
        assert!(s.ready(t0).is_empty());
        let done = dir
            .path()
            .join(std::ffi::OsStr::from_bytes(b"zapora_p\xf3\xb3noc.las.done"));
        std::fs::write(&done, b"").unwrap();
        s.saw(&done, false, t0);
        assert_eq!(s.ready(t0), vec![p]);
    }

    #[test]
    fn a_file_is_ready_after_settle_unless_it_keeps_changing() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.xyz");
        std::fs::write(&p, b"1 2 3\n").unwrap();
        let settle = Duration::from_millis(100);
        let mut s = Settler::new(settle);
        let t0 = Instant::now();
        s.saw(&p, false, t0);
        assert!(s.ready(t0).is_empty());
        std::fs::write(&p, b"1 2 3\n4 5 6\n").unwrap();
        // Changed size: the clock restarts at t0 + settle.
        assert!(s.ready(t0 + settle).is_empty());
        assert_eq!(s.ready(t0 + 2 * settle), vec![p.clone()]);
        // Handed out once.
        s.saw(&p, false, t0 + 3 * settle);
        assert!(s.ready(t0 + 5 * settle).is_empty());
    }

    #[test]
    fn a_rename_or_a_done_marker_makes_a_file_ready_at_once() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.xyz");
        let b = dir.path().join("b.xyz");
        std::fs::write(&a, b"1 2 3\n").unwrap();
        std::fs::write(&b, b"1 2 3\n").unwrap();
        let mut s = Settler::new(Duration::from_secs(3600));
        let t0 = Instant::now();
        s.saw(&a, true, t0);
        s.saw(&b, false, t0);
        assert_eq!(s.ready(t0), vec![a.clone()]);
        std::fs::write(dir.path().join("b.xyz.done"), b"").unwrap();
        s.saw(&dir.path().join("b.xyz.done"), false, t0);
        assert_eq!(s.ready(t0), vec![b.clone()]);
    }

    #[cfg(unix)]
    #[test]
    fn symlinks_are_not_followed() {
        let dir = tempfile::tempdir().unwrap();
        let outside = tempfile::tempdir().unwrap();
        let target = outside.path().join("secret.xyz");
        std::fs::write(&target, b"1 2 3\n").unwrap();
        std::os::unix::fs::symlink(&target, dir.path().join("link.xyz")).unwrap();
        std::fs::write(dir.path().join("real.xyz"), b"1 2 3\n").unwrap();
        let found = scan(dir.path()).unwrap();
        assert_eq!(found, vec![dir.path().join("real.xyz")]);
        let mut s = Settler::new(Duration::ZERO);
        s.saw(&dir.path().join("link.xyz"), true, Instant::now());
        assert!(s.ready(Instant::now()).is_empty());
    }
}
