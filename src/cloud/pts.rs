//! Leica PTS points (reader and writer).
//!
//! In: a text file of blocks, each a count line (one integer) followed by that many point lines
//! `x y z [intensity] [r g b]` (3, 4, 6 or 7 space- or tab-separated numbers). Cyclone writes one
//! block per scan when several scans are exported into one file. Blank lines are skipped, CRLF is
//! accepted.
//! Out: a [`PointSource`] yielding the points in file order, one scan per block, no origin (PTS
//! carries none). Because the blocks are only found while reading, [`SourceInfo::scans`] and
//! [`SourceInfo::declared_points`] grow as blocks are reached: after the last chunk they describe
//! the whole file.
//!
//! The count is authoritative: point lines after a complete block that do not start a new block
//! (a count line) are not read, with a warning in the log, as other PTS readers do.
//!
//! Every count is checked against the bytes left in the file before it is trusted (a point line
//! is at least `0 0 0` and a line end, 6 bytes), so a lying count is an error at its line, not a
//! long read into nothing. At most [`MAX_BLOCKS`] blocks per file: a count of 0 needs no bytes,
//! so the size check alone does not bound the number of blocks.

use std::fs::File;
use std::io::{Seek, SeekFrom, Write};
use std::path::Path;

use super::ascii::{
    LineShape, TextBlocks, WRITE_BUFFER_BYTES, WriteError, last_token, parse_number, show, tokens,
    trim,
};
use super::{CloudError, Format, PointChunk, PointSource, ScanInfo, SourceInfo, check_finite};

/// Smallest point line: `0 0 0` plus a line end.
const MIN_POINT_LINE_BYTES: u64 = 6;
/// Most blocks (scans) accepted in one file, as for PTX ([`super::ptx::MAX_SCANS`]). A block
/// costs its [`ScanInfo`] until the file is closed, and an empty one (`0`) only two bytes of
/// file, so without a bound a file of empty blocks would hold 24 times its size in memory.
pub const MAX_BLOCKS: usize = super::ptx::MAX_SCANS;

/// Streaming PTS reader.
#[derive(Debug)]
pub struct PtsSource {
    info: SourceInfo,
    lines: TextBlocks,
    /// Points still expected in the current block.
    left_in_block: u64,
    /// Line of the current block's count, and its count (for truncation messages).
    block_line: u64,
    block_count: u64,
    /// Index in the file of the next point.
    next_index: u64,
    /// The point lines read so far, for telling a last line cut short.
    shape: LineShape,
    done: bool,
}

impl PtsSource {
    /// Opens the file and reads its first count line.
    pub fn open(path: &Path) -> Result<Self, CloudError> {
        let lines = TextBlocks::open_at(path, Format::Pts, 0, 1)?;
        let mut source = Self {
            info: SourceInfo {
                path: path.to_path_buf(),
                format: Format::Pts,
                declared_points: Some(0),
                scans: Vec::new(),
                acquired_at: None,
            },
            lines,
            left_in_block: 0,
            block_line: 0,
            block_count: 0,
            next_index: 0,
            shape: LineShape::default(),
            done: false,
        };
        if !source.next_block()? {
            return Err(CloudError::invalid(
                path,
                Format::Pts,
                "the file has no point count line (it is empty or blank)",
            ));
        }
        Ok(source)
    }

    /// Reads the next count line and starts its block. Returns `false` at the end of the file.
    fn next_block(&mut self) -> Result<bool, CloudError> {
        let remaining_after = |lines: &TextBlocks| lines.remaining_bytes();
        loop {
            let Some((no, line)) = self.lines.next_line()? else {
                return Ok(false);
            };
            let t = trim(line);
            if t.is_empty() {
                continue;
            }
            let count = match parse_count(t) {
                Ok(c) => c,
                Err(why) if self.info.scans.is_empty() => return Err(self.lines.error_at(no, why)),
                Err(_) => {
                    // The count is what PTS readers honour (PDAL does too): more point lines
                    // than it declares are left unread, loudly, rather than guessed at.
                    tracing::warn!(
                        path = %self.lines.path().display(),
                        line = no,
                        block_line = self.block_line,
                        count = self.block_count,
                        "pts: ignoring the rest of the file: it holds more point lines than the count declares"
                    );
                    return Ok(false);
                }
            };
            if self.info.scans.len() == MAX_BLOCKS {
                return Err(self.lines.error_at(
                    no,
                    format!("more than {MAX_BLOCKS} blocks (scans) in one file"),
                ));
            }
            let remaining = remaining_after(&self.lines);
            // The last line may lack its line end: one byte less.
            let need = count.saturating_mul(MIN_POINT_LINE_BYTES).saturating_sub(1);
            if need > remaining {
                return Err(self.lines.error_at(
                    no,
                    format!(
                        "the count {count} needs at least {need} more bytes, but only {remaining} remain: truncated file or wrong count"
                    ),
                ));
            }
            self.block_line = no;
            self.block_count = count;
            self.left_in_block = count;
            self.info.scans.push(ScanInfo {
                points: Some(count),
                origin: None,
            });
            self.info.declared_points = Some(self.info.declared_points.unwrap_or(0) + count);
            return Ok(true);
        }
    }
}

/// A point line: x, y, z and optional intensity and colour, all numbers; and its number of
/// fields.
fn parse_point(t: &[u8]) -> Result<([f64; 3], usize), String> {
    let mut p = [0.0; 3];
    let mut k = 0usize;
    for field in tokens(t) {
        if k >= 7 {
            k += 1;
            break;
        }
        let v = parse_number(field).map_err(|m| format!("field {}: {m}", k + 1))?;
        if k < 3 {
            p[k] = v;
        }
        k += 1;
    }
    if matches!(k, 3 | 4 | 6 | 7) {
        Ok((p, k))
    } else {
        let what = if k > 7 {
            "more than 7".to_string()
        } else {
            k.to_string()
        };
        Err(format!(
            "a PTS point has 3, 4, 6 or 7 fields (x y z [intensity] [r g b]), found {what}"
        ))
    }
}

/// A count line: one non-negative integer.
fn parse_count(t: &[u8]) -> Result<u64, String> {
    let n_tokens = tokens(t).count();
    if n_tokens != 1 || !t.iter().all(u8::is_ascii_digit) {
        return Err(format!(
            "expected a point count (one integer), found {} with {n_tokens} fields",
            show(t)
        ));
    }
    std::str::from_utf8(t)
        .ok()
        .and_then(|s| s.parse::<u64>().ok())
        .ok_or_else(|| format!("the point count {} is out of range", show(t)))
}

impl PointSource for PtsSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    /// After an error the source is finished: later calls return `Ok(false)`.
    fn next_chunk(
        &mut self,
        chunk: &mut PointChunk,
        max_points: usize,
    ) -> Result<bool, CloudError> {
        chunk.xyz.clear();
        if self.done {
            return Ok(false);
        }
        while self.left_in_block == 0 {
            match self.next_block() {
                Ok(true) => {}
                Ok(false) => {
                    self.done = true;
                    return Ok(false);
                }
                Err(e) => {
                    self.done = true;
                    return Err(e);
                }
            }
        }
        chunk.scan = self.info.scans.len() - 1;
        let want = (max_points.max(1) as u64).min(self.left_in_block);
        let result = self.read_points(chunk, want);
        if result.is_err() {
            self.done = true;
        }
        result.map(|()| true)
    }
}

impl PtsSource {
    /// Reads `want` point lines of the current block into `chunk`.
    fn read_points(&mut self, chunk: &mut PointChunk, want: u64) -> Result<(), CloudError> {
        let mut read = 0;
        while read < want {
            let Some((no, line, ended)) = self.lines.next_line_end()? else {
                let got = self.block_count - self.left_in_block;
                return Err(self.lines.error_at(
                    self.lines.line,
                    format!(
                        "truncated: the block counted on line {} declares {} points, but the file ends after {got}",
                        self.block_line, self.block_count
                    ),
                ));
            };
            let t = trim(line);
            if t.is_empty() {
                continue;
            }
            // The count cannot tell a last line cut short: its shape can (see `LineShape`).
            if !ended && let Some(why) = self.shape.cut(tokens(t).count(), last_token(t)) {
                return Err(self.lines.error_at(no, why));
            }
            let parsed = parse_point(t);
            if let Ok((_, width)) = parsed {
                self.shape.note(width, last_token(t));
            }
            let (p, _) = parsed.map_err(|m| self.lines.error_at(no, m))?;
            check_finite(self.lines.path(), self.next_index, p)?;
            chunk.xyz.push(p);
            self.next_index += 1;
            self.left_in_block -= 1;
            read += 1;
        }
        Ok(())
    }
}

/// Writes `points` as one PTS block: the count line, then `x y z` lines with `decimals` digits
/// after the decimal point (4 is the usual export for coordinates in metres: 0.1 mm). No
/// intensity or colour is written. Returns the number of points written.
///
/// The count is not known before the points have been iterated, so the points are first written
/// to an anonymous temporary file next to `path`, then copied behind the count line. A
/// non-finite coordinate stops the write with [`WriteError::NonFinite`] and `path` is not
/// created.
pub fn write(
    path: &Path,
    points: impl IntoIterator<Item = [f64; 3]>,
    decimals: usize,
) -> Result<u64, WriteError> {
    let mut body = spill_file(path)?;
    let n = {
        let mut w = std::io::BufWriter::with_capacity(WRITE_BUFFER_BYTES, &mut body);
        let n = super::ascii::write_lines(&mut w, path, points, b' ', decimals)?;
        w.flush().map_err(|e| WriteError::io(path, e))?;
        n
    };
    let mut out = File::create(path).map_err(|e| WriteError::io(path, e))?;
    writeln!(out, "{n}").map_err(|e| WriteError::io(path, e))?;
    copy_back(&mut body, &mut out, path)?;
    Ok(n)
}

/// An anonymous temporary file in the folder of `path` (same file system, so the copy is cheap
/// and there is room where the output goes).
pub(crate) fn spill_file(path: &Path) -> Result<File, WriteError> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    tempfile::tempfile_in(dir).map_err(|e| WriteError::io(path, e))
}

/// Copies the whole of `body` (rewound) to the end of `out` and flushes it.
pub(crate) fn copy_back(body: &mut File, out: &mut File, path: &Path) -> Result<(), WriteError> {
    body.seek(SeekFrom::Start(0))
        .map_err(|e| WriteError::io(path, e))?;
    std::io::copy(body, out).map_err(|e| WriteError::io(path, e))?;
    out.flush().map_err(|e| WriteError::io(path, e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn count_lines() {
        assert_eq!(parse_count(b"42"), Ok(42));
        assert!(parse_count(b"1 2 3").is_err());
        assert!(parse_count(b"-3").is_err());
        assert!(parse_count(b"99999999999999999999999").is_err());
    }
}
