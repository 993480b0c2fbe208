//! Fuzz target: bytes as an E57 file. The reader must return Ok or an error, never panic, and
//! never allocate beyond the fuzzer's memory limit.
//!
//! Random bytes almost never carry valid page checksums, which would stop every input at the
//! first page. So the first input byte picks a mode: odd = the rest is the file's logical
//! content (pages without checksums): it is cut into 1020-byte pages, each given its CRC32C,
//! and the header's physical length is set to match, so mutations reach the XML parser and the
//! packet decoder. Even = the rest is written as it is.
#![no_main]

use damwatch::cloud::{PointChunk, PointSource, e57::E57Source};
use libfuzzer_sys::fuzz_target;

fn crc32c(data: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0x82F6_3B78
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

fn paginate(logical: &[u8]) -> Vec<u8> {
    let mut logical = logical.to_vec();
    let pages = logical.len().div_ceil(1020).max(1);
    if logical.len() >= 24 {
        logical[16..24].copy_from_slice(&(pages as u64 * 1024).to_le_bytes());
    }
    let mut out = Vec::with_capacity(pages * 1024);
    for i in 0..pages {
        let mut page =
            logical[(i * 1020).min(logical.len())..((i + 1) * 1020).min(logical.len())].to_vec();
        page.resize(1020, 0);
        let crc = crc32c(&page);
        out.extend_from_slice(&page);
        out.extend_from_slice(&crc.to_be_bytes());
    }
    out
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let bytes = if mode & 1 == 1 {
        paginate(rest)
    } else {
        rest.to_vec()
    };
    // The readers take a path: one scratch file per fuzzing process.
    let path = std::env::temp_dir().join(format!("damwatch-fuzz-{}.e57", std::process::id()));
    if std::fs::write(&path, &bytes).is_err() {
        return;
    }
    if let Ok(mut src) = E57Source::open(&path) {
        let mut chunk = PointChunk::default();
        while let Ok(true) = src.next_chunk(&mut chunk, 1000) {}
    }
});
