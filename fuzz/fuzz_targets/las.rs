//! Fuzz target for the LAS/LAZ reader: arbitrary bytes are written to a file and read to the end.
//! The reader must return an error or points, never panic, and never hand out more points than
//! its header declared or more per chunk than asked for.
//!
//! Seed the corpus with real files for a useful run, e.g. every `*.las`/`*.laz` of the sample
//! data copied into `fuzz/corpus/las/`.

#![no_main]

use std::io::Write;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicUsize, Ordering};

use damwatch::cloud::las::LasSource;
use damwatch::cloud::{PointChunk, PointSource};
use libfuzzer_sys::fuzz_target;

/// One scratch file per fuzzing process, rewritten for every input (the reader takes a path).
fn scratch() -> &'static tempfile::TempPath {
    static FILE: OnceLock<tempfile::TempPath> = OnceLock::new();
    FILE.get_or_init(|| {
        tempfile::Builder::new()
            .suffix(".las")
            .tempfile()
            .expect("cannot create the scratch file")
            .into_temp_path()
    })
}

/// The laz decoder has debug assertions that corrupt data can trip (for one, `sym < (1 << 16)`
/// in its arithmetic decoder); the reader catches such panics and returns an error. libFuzzer's
/// panic hook would abort on them anyway, so it is replaced by one that only counts: a panic that
/// escapes the reader still aborts, through libfuzzer-sys's own check around every input.
fn quiet_caught_panics() {
    static ONCE: OnceLock<()> = OnceLock::new();
    ONCE.get_or_init(|| {
        std::panic::set_hook(Box::new(|info| {
            static SEEN: AtomicUsize = AtomicUsize::new(0);
            if SEEN.fetch_add(1, Ordering::Relaxed) == 0 {
                eprintln!("first panic inside a dependency (caught by the reader?): {info}");
            }
        }));
    });
}

fuzz_target!(|data: &[u8]| {
    quiet_caught_panics();
    let path = scratch();
    {
        let mut f = std::fs::File::create(path).expect("cannot rewrite the scratch file");
        f.write_all(data).expect("cannot write the scratch file");
    }
    let Ok(mut source) = LasSource::open(path) else {
        return;
    };
    let declared = source.info().declared_points.unwrap_or(0);
    let mut chunk = PointChunk::default();
    let mut total = 0u64;
    while let Ok(true) = source.next_chunk(&mut chunk, 10_000) {
        assert!(chunk.xyz.len() <= 10_000);
        total += chunk.xyz.len() as u64;
        assert!(total <= declared, "more points than the header declared");
    }
});
