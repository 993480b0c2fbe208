//! Which files in a drop folder are complete epochs.
//!
//! In: the drop folder, file-system events (as hints: never parsed on Create) and the clock.
//! Out: paths of complete files, each once per (size, mtime). A file is complete when it
//! appeared by a rename into the folder, or a fresh marker `NAME.done` exists, or its size and
//! mtime have been stable for `settle`; and in every case its sidecar (the `NAME.json` that
//! ingest reads, see [`crate::ingest::sidecar_path`]), when there is one, is complete too.
//! Names starting with `.` or ending in `.part`, `.tmp`, `.crdownload`, and the sidecars
//! (`*.json`, `*.done`, `*.error.txt`) are never epochs. Symlinks are not followed (a link could
//! lead out of the drop folder).
//!
//! The sidecar:
//! - Its size and mtime are part of the settle check: a sidecar that appears or changes restarts
//!   the scan's clock, and an event on `NAME.json` is an event on the scans it belongs to.
//! - A scan taken early (renamed, or marked done) is taken only once its sidecar is stable from
//!   one check to the next and is a whole JSON text (a sidecar cut short is not); a sidecar that
//!   never becomes one is taken with its scan after `settle`, and the epoch fails naming it.
//! - A scan that appeared by a rename and has no sidecar waits [`SIDECAR_GRACE`] (at most
//!   `settle`) for one: scanner software often renames the scan into place and writes the
//!   sidecar just after.
//! - A sidecar that appears or changes after its scan was taken (read by the pipeline) is not
//!   read: the scan is not processed again. The settler logs a warning naming both files, once
//!   `settle` has passed without a new version of the scan (a scanner that always exports
//!   `scan.las` writes the next scan's sidecar first, then the scan).
//!
//! A `NAME.done` marker counts only for the version of the file written before it: a marker
//! with an older mtime than the file, or the same marker that was there when an earlier version
//! of the file was taken, is stale (left from an earlier drop of that name) and does not count;
//! the file then settles.

use std::collections::{HashMap, HashSet};
use std::os::unix::ffi::OsStrExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

use crate::ingest::{FileStamp, MAX_SIDECAR_BYTES, sidecar_version};

/// How long a scan that appeared by a rename waits for its sidecar, at most (never longer than
/// `settle`). Scanner software that renames the scan into place and then writes the sidecar does
/// so within a fraction of a second; 2 s covers a slow share, and delays a scan without one by
/// no more than that.
pub const SIDECAR_GRACE: Duration = Duration::from_secs(2);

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
    /// Its sidecar as last looked at (`None`: it has none).
    side: Option<FileStamp>,
    stable_since: Instant,
    renamed: bool,
}

/// A file handed out, with the stamps it and its sidecar had then (the sidecar's is noted again
/// when the file is read, see [`Settler::reading`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Taken {
    stamp: Stamp,
    side: Option<FileStamp>,
    /// Whether it is being read or was read; until then (it waits its turn) a sidecar that
    /// arrives is read with it.
    read: bool,
}

/// A sidecar that appeared or changed after its scan was taken, waiting to be warned about.
#[derive(Debug)]
struct Late {
    /// The scan it belongs to.
    scan: PathBuf,
    /// The sidecar's version that arrived late.
    side: FileStamp,
    /// When it was seen (as that version).
    since: Instant,
    /// The version of the scan that was taken, still in the drop folder; `None`: the scan was
    /// filed away (archived or quarantined) after it was processed.
    version: Option<Stamp>,
}

/// `path` + `.done`.
fn marker_path(path: &Path) -> PathBuf {
    let mut d = path.as_os_str().to_owned();
    d.push(".done");
    PathBuf::from(d)
}

/// True when `path` holds a whole JSON text (a sidecar cut short does not). A file too large
/// for a sidecar is not read: it waits for `settle`, and ingest says what is wrong with it.
fn is_whole_json(path: &Path) -> bool {
    let small = std::fs::metadata(path).is_ok_and(|m| m.len() <= MAX_SIDECAR_BYTES);
    small
        && std::fs::read(path)
            .is_ok_and(|b| serde_json::from_slice::<serde::de::IgnoredAny>(&b).is_ok())
}

/// True when the sidecar `NAME.json` can be the one of `scan`: `scan` is `NAME` itself
/// (`scan.las.json` of `scan.las`) or `NAME.EXT` (`scan.json` of `scan.las`), the two forms
/// ingest looks for, in the same folder.
fn is_sidecar_of(sidecar: &Path, scan: &Path) -> bool {
    let Some(base) = sidecar
        .file_name()
        .and_then(|n| n.as_bytes().strip_suffix(b".json"))
    else {
        return false;
    };
    scan.parent() == sidecar.parent()
        && (scan.file_name().map(OsStrExt::as_bytes) == Some(base)
            || scan.with_extension("json") == sidecar)
}

/// Tracks candidate files until they are complete.
#[derive(Debug, Default)]
pub struct Settler {
    settle: Duration,
    watched: HashMap<PathBuf, Watched>,
    /// Files already handed out, with the stamp they had (a changed file is handed out again;
    /// the store's hash check makes that harmless).
    taken: HashMap<PathBuf, Taken>,
    /// The `.done` marker each file had when a version of it was handed out: the same marker
    /// does not make a later version ready. Kept when a file is forgotten (a file of that name
    /// may come back, the marker staying).
    markers: HashMap<PathBuf, Stamp>,
    /// Files handed out and then filed away (gone from the drop folder after processing): a
    /// sidecar arriving for one of them came too late.
    filed: HashSet<PathBuf>,
    /// Sidecars that arrived after their scan was taken, by sidecar path.
    late: HashMap<PathBuf, Late>,
}

impl Settler {
    /// A settler that waits `settle` for a stable size and mtime.
    pub fn new(settle: Duration) -> Self {
        Self {
            settle,
            ..Self::default()
        }
    }

    /// How long a renamed scan without a sidecar waits for one.
    fn grace(&self) -> Duration {
        SIDECAR_GRACE.min(self.settle)
    }

    /// Notes a file seen by a scan or an event; `renamed` when it appeared by a rename. An
    /// event on a sidecar or a `.done` marker is one on the scans it belongs to.
    pub fn saw(&mut self, path: &Path, renamed: bool, now: Instant) {
        let Some(name) = path.file_name().map(|n| n.to_string_lossy()) else {
            return;
        };
        if !is_candidate_name(&name) {
            let bytes = path.file_name().map(OsStrExt::as_bytes).unwrap_or_default();
            if let Some(base) = bytes.strip_suffix(b".done") {
                // `NAME.done` makes NAME ready: look at NAME again.
                let target = path.with_file_name(std::ffi::OsStr::from_bytes(base));
                self.saw(&target, false, now);
            } else if bytes.ends_with(b".json") {
                self.saw_sidecar(path, now);
            }
            return;
        }
        let Some(st) = stamp(path) else {
            self.watched.remove(path);
            return;
        };
        // A file of this name is here again.
        self.filed.remove(path);
        let side = sidecar_version(path);
        if let Some(t) = self.taken.get(path).copied()
            && t.stamp == st
        {
            self.late_sidecar(path, t, side, now);
            return;
        }
        let side = side.map(|(_, s)| s);
        match self.watched.get_mut(path) {
            Some(w) => {
                if w.stamp != st || w.side != side {
                    w.stamp = st;
                    w.side = side;
                    w.stable_since = now;
                }
                w.renamed |= renamed;
            }
            None => {
                self.watched.insert(
                    path.to_path_buf(),
                    Watched {
                        stamp: st,
                        side,
                        stable_since: now,
                        renamed,
                    },
                );
            }
        }
    }

    /// An event on the sidecar `sidecar`: the scans in its folder it can belong to are looked
    /// at again (a scan waiting restarts its clock, a scan taken already has a late sidecar);
    /// with no such scan there, a scan of that name filed away after processing had one late.
    fn saw_sidecar(&mut self, sidecar: &Path, now: Instant) {
        let Some(dir) = sidecar.parent() else { return };
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        let scans: Vec<PathBuf> = entries
            .filter_map(Result::ok)
            .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
            .map(|e| e.path())
            .filter(|p| {
                p.file_name()
                    .is_some_and(|n| is_candidate_name(&n.to_string_lossy()))
                    && is_sidecar_of(sidecar, p)
            })
            .collect();
        if !scans.is_empty() {
            for p in scans {
                self.saw(&p, false, now);
            }
            return;
        }
        let Some(scan) = self
            .filed
            .iter()
            .find(|p| is_sidecar_of(sidecar, p))
            .cloned()
        else {
            return;
        };
        match sidecar_version(&scan) {
            Some((p, side)) if p == sidecar => {
                let fresh = self.late.get(&p).is_none_or(|l| l.side != side);
                if fresh {
                    self.late.insert(
                        p,
                        Late {
                            scan,
                            side,
                            since: now,
                            version: None,
                        },
                    );
                }
            }
            _ => {}
        }
    }

    /// A taken file `path` (still the version `t`) has the sidecar `side` now: if that is not
    /// the one it had when it was read, it arrived late.
    fn late_sidecar(
        &mut self,
        path: &Path,
        t: Taken,
        side: Option<(PathBuf, FileStamp)>,
        now: Instant,
    ) {
        if side.as_ref().map(|(_, s)| *s) == t.side {
            return;
        }
        if let Some(taken) = self.taken.get_mut(path) {
            taken.side = side.as_ref().map(|(_, s)| *s);
        }
        self.late.retain(|_, l| l.scan != path);
        if !t.read {
            // Not read yet: it will be, with this sidecar.
            return;
        }
        if let Some((p, s)) = side {
            self.late.insert(
                p,
                Late {
                    scan: path.to_path_buf(),
                    side: s,
                    since: now,
                    version: Some(t.stamp),
                },
            );
        }
    }

    /// Whether the marker `NAME.done` of `path` (at `st`) counts: it exists, is not older than
    /// the file, and is not the marker the file had when an earlier version was taken.
    fn fresh_marker(&self, path: &Path, st: &Stamp) -> bool {
        let Some(m) = stamp(&marker_path(path)) else {
            return false;
        };
        let not_older = match (m.mtime, st.mtime) {
            (Some(marker), Some(file)) => marker >= file,
            // Without mtimes (a file system that has none), only the other rule applies.
            _ => true,
        };
        not_older && self.markers.get(path) != Some(&m)
    }

    /// The files complete at `now`, in name order; each is handed out once per stamp. Also
    /// logs the sidecars that arrived too late for their scan (see the module doc).
    pub fn ready(&mut self, now: Instant) -> Vec<PathBuf> {
        let mut out = Vec::new();
        let paths: Vec<PathBuf> = self.watched.keys().cloned().collect();
        for p in paths {
            let Some(st) = stamp(&p) else {
                self.watched.remove(&p);
                continue;
            };
            let side = sidecar_version(&p);
            let side_stamp = side.as_ref().map(|(_, s)| *s);
            let marker = self.fresh_marker(&p, &st);
            let (settle, grace) = (self.settle, self.grace());
            let Some(w) = self.watched.get_mut(&p) else {
                continue;
            };
            if w.stamp != st {
                // Still being written.
                w.stamp = st;
                w.side = side_stamp;
                w.stable_since = now;
                w.renamed = false;
                continue;
            }
            if w.side != side_stamp {
                // Its sidecar appeared or is being written: the scan waits for it.
                w.side = side_stamp;
                w.stable_since = now;
                continue;
            }
            let waited = now.duration_since(w.stable_since);
            let side_whole = side.as_ref().is_none_or(|(sp, _)| is_whole_json(sp));
            let early =
                side_whole && (marker || (w.renamed && (side.is_some() || waited >= grace)));
            if early || waited >= settle {
                self.watched.remove(&p);
                self.taken.insert(
                    p.clone(),
                    Taken {
                        stamp: st,
                        side: side_stamp,
                        read: false,
                    },
                );
                match stamp(&marker_path(&p)) {
                    Some(m) => self.markers.insert(p.clone(), m),
                    None => self.markers.remove(&p),
                };
                self.late.retain(|_, l| l.scan != p);
                out.push(p);
            }
        }
        self.warn_late(now);
        out.sort();
        out
    }

    /// Logs, once, each late sidecar that stayed as it is for `settle` while its scan stayed
    /// the version taken (or, filed away, did not come back): a new version of the scan in that
    /// time means the sidecar was written ahead of it, and it is settled with it instead.
    fn warn_late(&mut self, now: Instant) {
        let settle = self.settle;
        let sidecars: Vec<PathBuf> = self.late.keys().cloned().collect();
        for sp in sidecars {
            let Some(l) = self.late.get_mut(&sp) else {
                continue;
            };
            match sidecar_version(&l.scan) {
                Some((p, s)) if p == sp => {
                    if s != l.side {
                        // Changed again: still being written.
                        l.side = s;
                        l.since = now;
                        continue;
                    }
                }
                // Removed, or another file is the scan's sidecar now.
                _ => {
                    self.late.remove(&sp);
                    continue;
                }
            }
            if now.duration_since(l.since) < settle {
                continue;
            }
            let still = match l.version {
                Some(v) => stamp(&l.scan) == Some(v),
                None => stamp(&l.scan).is_none(),
            };
            if still {
                match l.version {
                    Some(_) => tracing::warn!(
                        scan = %l.scan.display(),
                        sidecar = %sp.display(),
                        "a sidecar arrived or changed after its scan was taken: the scan's epoch was stored without it (or with its earlier content), and the scan is not processed again for it (see \"A sidecar that arrives late\" in the operator's guide)"
                    ),
                    None => tracing::warn!(
                        scan = %l.scan.display(),
                        sidecar = %sp.display(),
                        "a sidecar arrived after its scan was processed and filed away: the scan's epoch was stored without it, the sidecar stays in the drop folder, and it would be read with the next scan of that name (see \"A sidecar that arrives late\" in the operator's guide)"
                    ),
                }
            }
            self.late.remove(&sp);
        }
    }

    /// Notes that `path` is about to be read: the sidecar it has now is the one its epoch
    /// gets (ingest fails the read as changed if it changes before the read is done), so only
    /// a later one is late.
    pub fn reading(&mut self, path: &Path) {
        let side = sidecar_version(path).map(|(_, s)| s);
        if let Some(t) = self.taken.get_mut(path) {
            t.side = side;
            t.read = true;
        }
        self.late.retain(|_, l| l.scan != path);
    }

    /// Forgets a file (changed, or to be read again), so a new file of the same name is taken
    /// again.
    pub fn forget(&mut self, path: &Path) {
        self.taken.remove(path);
        self.watched.remove(path);
        self.late.retain(|_, l| l.scan != path);
    }

    /// Forgets a file that was processed and is gone from the drop folder (filed away): a
    /// sidecar that arrives for it afterwards is late.
    pub fn filed_away(&mut self, path: &Path) {
        self.forget(path);
        self.filed.insert(path.to_path_buf());
    }

    /// True when nothing is waiting to settle (nor a late sidecar to be told).
    pub fn is_idle(&self) -> bool {
        self.watched.is_empty() && self.late.is_empty()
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
    fn a_rename_or_a_done_marker_makes_a_file_ready_early() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.xyz");
        let b = dir.path().join("b.xyz");
        let c = dir.path().join("c.xyz");
        std::fs::write(&a, b"1 2 3\n").unwrap();
        std::fs::write(&b, b"1 2 3\n").unwrap();
        std::fs::write(&c, b"1 2 3\n").unwrap();
        std::fs::write(dir.path().join("c.xyz.json"), br#"{"water_level": 1.5}"#).unwrap();
        let mut s = Settler::new(Duration::from_secs(3600));
        let t0 = Instant::now();
        s.saw(&a, true, t0);
        s.saw(&b, false, t0);
        s.saw(&c, true, t0);
        // Renamed with its sidecar there: at once; renamed without one: after the grace.
        assert_eq!(s.ready(t0), vec![c.clone()]);
        std::fs::write(dir.path().join("b.xyz.done"), b"").unwrap();
        s.saw(&dir.path().join("b.xyz.done"), false, t0);
        assert_eq!(s.ready(t0), vec![b.clone()]);
        assert!(
            s.ready(t0 + SIDECAR_GRACE - Duration::from_millis(1))
                .is_empty()
        );
        assert_eq!(s.ready(t0 + SIDECAR_GRACE), vec![a.clone()]);
    }

    #[test]
    fn a_renamed_scan_waits_for_a_sidecar_that_is_being_written() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.las");
        let side = dir.path().join("a.json");
        std::fs::write(&a, b"1 2 3\n").unwrap();
        let settle = Duration::from_secs(60);
        let mut s = Settler::new(settle);
        let t0 = Instant::now();
        s.saw(&a, true, t0);
        let t1 = t0 + Duration::from_millis(500);
        // Half a sidecar (the stem form `a.json` of `a.las`): the event re-arms the scan.
        std::fs::write(&side, br#"{"water_level": 10"#).unwrap();
        s.saw(&side, false, t1);
        assert!(s.ready(t1).is_empty());
        // Past the grace, and stable, but not a whole JSON text: it waits on.
        assert!(s.ready(t0 + 2 * SIDECAR_GRACE).is_empty());
        std::fs::write(&side, br#"{"water_level": 101.5}"#).unwrap();
        let t2 = t0 + 3 * SIDECAR_GRACE;
        assert!(s.ready(t2).is_empty(), "changed: waits one more check");
        assert_eq!(s.ready(t2 + Duration::from_millis(1)), vec![a.clone()]);
        // Broken for good: taken after `settle` (the epoch fails naming the sidecar).
        let b = dir.path().join("b.las");
        std::fs::write(&b, b"1 2 3\n").unwrap();
        std::fs::write(dir.path().join("b.las.json"), b"{").unwrap();
        s.saw(&b, true, t2);
        assert!(s.ready(t2 + settle - Duration::from_millis(1)).is_empty());
        assert_eq!(s.ready(t2 + settle), vec![b]);
    }

    #[test]
    fn a_stale_done_marker_does_not_count() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.xyz");
        let done = dir.path().join("a.xyz.done");
        let settle = Duration::from_secs(60);
        let mut s = Settler::new(settle);
        let t0 = Instant::now();
        std::fs::write(&a, b"1 2 3\n").unwrap();
        std::fs::write(&done, b"").unwrap();
        s.saw(&a, false, t0);
        assert_eq!(s.ready(t0), vec![a.clone()]);
        // Written again over the same name, the marker left as it was: it does not count for
        // the new version (the same marker as before), even with the file's mtime set back
        // before the marker's (a copy that keeps times).
        std::fs::write(&a, b"1 2 3\n4 5 6\n").unwrap();
        let old = std::fs::metadata(&done).unwrap().modified().unwrap() - Duration::from_secs(10);
        std::fs::File::options()
            .write(true)
            .open(&a)
            .unwrap()
            .set_modified(old)
            .unwrap();
        s.saw(&a, false, t0);
        assert!(s.ready(t0).is_empty());
        assert!(s.ready(t0 + settle - Duration::from_millis(1)).is_empty());
        assert_eq!(s.ready(t0 + settle), vec![a.clone()]);

        // A marker older than the file (a new settler: the daemon restarted) does not count.
        let mut s = Settler::new(settle);
        let future =
            std::fs::metadata(&done).unwrap().modified().unwrap() + Duration::from_secs(10);
        std::fs::File::options()
            .write(true)
            .open(&a)
            .unwrap()
            .set_modified(future)
            .unwrap();
        s.saw(&a, false, t0);
        assert!(s.ready(t0).is_empty());
        // A new marker written after the file counts.
        std::fs::write(&done, b"").unwrap();
        std::fs::File::options()
            .write(true)
            .open(&done)
            .unwrap()
            .set_modified(future + Duration::from_secs(1))
            .unwrap();
        s.saw(&done, false, t0);
        assert_eq!(s.ready(t0), vec![a]);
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
