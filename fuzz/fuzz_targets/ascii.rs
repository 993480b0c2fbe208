//! Fuzzes the delimited-text (XYZ/CSV/TXT) reader: arbitrary bytes in a `.xyz` file give points
//! or an error, never a panic, and every point delivered is finite.
#![no_main]

use damwatch::cloud::{self, PointChunk, ReadOptions};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    // The readers take a path: one scratch file per fuzzing process.
    let path = std::env::temp_dir().join(format!("damwatch-fuzz-{}.xyz", std::process::id()));
    if std::fs::write(&path, data).is_err() {
        return;
    }
    if let Ok(mut source) = cloud::open(&path, &ReadOptions::default()) {
        let mut chunk = PointChunk::default();
        // Small chunks reach the chunk-boundary paths with small inputs.
        while let Ok(true) = source.next_chunk(&mut chunk, 7) {
            assert!(chunk.xyz.iter().flatten().all(|v| v.is_finite()));
        }
    }
});
