//! Fuzz target: arbitrary bytes as a PTX file. The reader must return Ok or an error, never
//! panic, and never allocate beyond the fuzzer's memory limit.
#![no_main]

use damwatch::cloud::{PointChunk, PointSource, ptx::PtxSource};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    // The readers take a path: one scratch file per fuzzing process.
    let path = std::env::temp_dir().join(format!("damwatch-fuzz-{}.ptx", std::process::id()));
    if std::fs::write(&path, data).is_err() {
        return;
    }
    if let Ok(mut src) = PtxSource::open(&path) {
        let mut chunk = PointChunk::default();
        while let Ok(true) = src.next_chunk(&mut chunk, 1000) {}
    }
});
