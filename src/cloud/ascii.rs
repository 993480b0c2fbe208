//! Delimited-text points: XYZ, CSV, TXT (reader and writer), and the bounded line reader that the
//! other text formats (PTS, ASCII PLY) share.
//!
//! In: a text file with one point per line. Separators are runs of spaces or tabs, a comma or a
//! semicolon, detected from the first data lines. A first line that is not numeric is a header;
//! if it names columns `x`, `y` and `z` (any case, quotes allowed, as in `ID X Y Z Range Theta
//! Phi` from RiSCAN or `"X","Y","Z"` from CloudCompare) those columns are used, otherwise the
//! first three (or the ones [`AsciiSource::open`] is given). Lines starting with `#` or `//` and
//! blank lines are skipped; CRLF line ends and a UTF-8 byte-order mark are accepted.
//! Out: a [`PointSource`] yielding the points in file order, one scan, no origin.
//!
//! Not supported, with a clear error: decimal commas (`1,5;2,5;3,5` or `1,5 2,5 3,5`), lines
//! longer than [`MAX_LINE_BYTES`]. A comma-separated file written with decimal commas *and* comma
//! separators (`1,5,2,5,3,5`) cannot be told apart from six integer columns and is read as such.
//!
//! Speed: the file is read in blocks of [`BLOCK_BYTES`]; each block is cut at line ends into
//! pieces that are parsed in parallel on rayon with a fast float parser, and the pieces are put
//! back in file order, so point order is the file's.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::{CloudError, Format, PointChunk, PointSource, ScanInfo, SourceInfo, check_finite};

/// Longest line a text reader accepts, bytes (without the line end). Real point lines are well
/// under 1 KiB; the cap keeps a file without line ends (binary data, a runaway export) from being
/// buffered without bound.
pub const MAX_LINE_BYTES: usize = 64 * 1024;

/// Bytes read from the file at a time. 4 MiB is about 130 000 typical lines: enough work to split
/// over the cores, small enough to keep memory flat.
pub const BLOCK_BYTES: usize = 4 << 20;

/// Blocks smaller than this are parsed on one thread: below it, rayon's hand-off costs more than
/// it saves.
const PARALLEL_MIN_BYTES: usize = 256 << 10;

/// How many leading data lines are looked at to detect the separator and the header.
const SAMPLE_LINES: usize = 16;

// ---------------------------------------------------------------------------------------------
// Bounded line reader shared by the text formats.

/// Reads a text file in blocks of whole lines, counting lines, never holding more than
/// [`BLOCK_BYTES`] (and never a line longer than [`MAX_LINE_BYTES`]).
#[derive(Debug)]
pub(crate) struct TextBlocks {
    path: PathBuf,
    format: Format,
    file: File,
    file_len: u64,
    buf: Vec<u8>,
    /// Valid bytes in `buf`.
    len: usize,
    /// Next byte not yet handed out.
    cursor: usize,
    /// End of the complete lines in `buf`; `cursor..end` can be handed out.
    end: usize,
    eof: bool,
    /// File offset of `buf[0]`.
    offset: u64,
    /// Lines handed out so far (with the header lines the caller skipped before): the next line
    /// is number `line + 1`.
    pub(crate) line: u64,
}

impl TextBlocks {
    /// Opens `path` and positions at byte `offset`, where line number `first_line` starts.
    pub(crate) fn open_at(
        path: &Path,
        format: Format,
        offset: u64,
        first_line: u64,
    ) -> Result<Self, CloudError> {
        let mut file = File::open(path).map_err(|e| CloudError::io(path, e))?;
        let file_len = file.metadata().map_err(|e| CloudError::io(path, e))?.len();
        if offset > 0 {
            file.seek(SeekFrom::Start(offset))
                .map_err(|e| CloudError::io(path, e))?;
        }
        // Small files get a small buffer (it grows if the file does); large ones a full block.
        let cap = usize::try_from(file_len.saturating_sub(offset))
            .unwrap_or(BLOCK_BYTES)
            .saturating_add(1)
            .clamp(4096, BLOCK_BYTES);
        let mut blocks = Self {
            path: path.to_path_buf(),
            format,
            file,
            file_len,
            buf: vec![0; cap],
            len: 0,
            cursor: 0,
            end: 0,
            eof: false,
            offset,
            line: first_line.saturating_sub(1),
        };
        if offset == 0 && blocks.load()? && blocks.buf[..blocks.end].starts_with(b"\xEF\xBB\xBF") {
            // A UTF-8 byte-order mark (spreadsheet exports) is not part of the first line.
            blocks.cursor = 3;
        }
        Ok(blocks)
    }

    /// The file.
    pub(crate) fn path(&self) -> &Path {
        &self.path
    }

    /// Bytes of the file not yet handed out.
    pub(crate) fn remaining_bytes(&self) -> u64 {
        self.file_len
            .saturating_sub(self.offset + self.cursor as u64)
    }

    /// An [`CloudError::Invalid`] for line `line`.
    pub(crate) fn error_at(&self, line: u64, reason: impl std::fmt::Display) -> CloudError {
        CloudError::invalid(&self.path, self.format, format!("line {line}: {reason}"))
    }

    /// Makes sure `cursor..end` holds at least one line, reading more of the file if needed.
    /// Returns `false` at the end of the file.
    fn load(&mut self) -> Result<bool, CloudError> {
        if self.cursor < self.end {
            return Ok(true);
        }
        // Keep the unfinished tail, drop what was handed out.
        self.buf.copy_within(self.cursor..self.len, 0);
        self.offset += self.cursor as u64;
        self.len -= self.cursor;
        self.cursor = 0;
        self.end = 0;
        loop {
            while self.len < self.buf.len() && !self.eof {
                match self.file.read(&mut self.buf[self.len..]) {
                    Ok(0) => self.eof = true,
                    Ok(n) => self.len += n,
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                    Err(e) => return Err(CloudError::io(&self.path, e)),
                }
            }
            if self.len == 0 {
                return Ok(false);
            }
            if let Some(p) = memchr::memrchr(b'\n', &self.buf[..self.len]) {
                self.end = p + 1;
                return Ok(true);
            }
            if self.eof {
                self.end = self.len;
                return Ok(true);
            }
            if self.buf.len() < BLOCK_BYTES {
                // The file grew past the small buffer sized at open: take a full block.
                self.buf.resize(BLOCK_BYTES, 0);
                continue;
            }
            // A full block without a line end: the line is far over the cap.
            return Err(self.error_at(
                self.line + 1,
                format!(
                    "line is longer than {MAX_LINE_BYTES} bytes (no line end in the next {} bytes): not a text point file?",
                    self.len
                ),
            ));
        }
    }

    /// The next line (without its `\n` or `\r\n`) and its 1-based number, or `None` at the end.
    pub(crate) fn next_line(&mut self) -> Result<Option<(u64, &[u8])>, CloudError> {
        Ok(self.next_line_end()?.map(|(no, line, _)| (no, line)))
    }

    /// [`TextBlocks::next_line`], and whether a line end followed the line (`false`: the file
    /// ends inside it, see [`LineShape`]).
    pub(crate) fn next_line_end(&mut self) -> Result<Option<EndedLine<'_>>, CloudError> {
        if !self.load()? {
            return Ok(None);
        }
        let rest = &self.buf[self.cursor..self.end];
        let (len, advance) = match memchr::memchr(b'\n', rest) {
            Some(p) => (p, p + 1),
            None => (rest.len(), rest.len()),
        };
        self.line += 1;
        if len > MAX_LINE_BYTES {
            return Err(self.error_at(
                self.line,
                format!("line is {len} bytes long, more than the {MAX_LINE_BYTES} accepted"),
            ));
        }
        let start = self.cursor;
        self.cursor += advance;
        Ok(Some((
            self.line,
            strip_cr(&self.buf[start..start + len]),
            advance > len,
        )))
    }

    /// The rest of the current block of whole lines, without counting them: the caller adds the
    /// number of lines it found to [`TextBlocks::line`]. `None` at the end of the file.
    fn take_block(&mut self) -> Result<Option<&[u8]>, CloudError> {
        if !self.load()? {
            return Ok(None);
        }
        let start = self.cursor;
        self.cursor = self.end;
        Ok(Some(&self.buf[start..self.end]))
    }

    /// The current block of whole lines without consuming it (for looking ahead at the first
    /// lines); call [`TextBlocks::fill`] first.
    fn current(&self) -> &[u8] {
        &self.buf[self.cursor..self.end]
    }

    /// Loads a block if none is loaded.
    fn fill(&mut self) -> Result<(), CloudError> {
        self.load().map(|_| ())
    }
}

/// A line of [`TextBlocks::next_line_end`]: its 1-based number, its bytes without the line end,
/// and whether a line end followed it.
pub(crate) type EndedLine<'a> = (u64, &'a [u8], bool);

/// `line` without a trailing `\r`.
#[inline]
pub(crate) fn strip_cr(line: &[u8]) -> &[u8] {
    match line.split_last() {
        Some((b'\r', rest)) => rest,
        _ => line,
    }
}

/// `s` without leading and trailing spaces and tabs.
#[inline]
pub(crate) fn trim(s: &[u8]) -> &[u8] {
    let start = s
        .iter()
        .position(|&b| b != b' ' && b != b'\t')
        .unwrap_or(s.len());
    let end = s
        .iter()
        .rposition(|&b| b != b' ' && b != b'\t')
        .map_or(start, |p| p + 1);
    &s[start..end.max(start)]
}

/// Whether a (trimmed) line is a comment: `#...` or `//...`.
#[inline]
pub(crate) fn is_comment(t: &[u8]) -> bool {
    t.first() == Some(&b'#') || t.starts_with(b"//")
}

/// Whitespace-separated tokens of a line.
#[inline]
pub(crate) fn tokens(line: &[u8]) -> impl Iterator<Item = &[u8]> {
    line.split(|&b| b == b' ' || b == b'\t')
        .filter(|t| !t.is_empty())
}

/// Parses a number field, or says why not (naming decimal commas when that is the cause).
#[inline]
pub(crate) fn parse_number(field: &[u8]) -> Result<f64, String> {
    match fast_float2::parse::<f64, _>(field) {
        Ok(v) => Ok(v),
        Err(_) => Err(not_a_number(field)),
    }
}

/// The message for a field that is not a number.
#[cold]
pub(crate) fn not_a_number(field: &[u8]) -> String {
    if looks_like_decimal_comma(field) {
        format!(
            "{} looks like a number with a decimal comma: decimal commas are not supported, export with a decimal point",
            show(field)
        )
    } else if field.is_empty() {
        "empty field where a number was expected".to_string()
    } else {
        format!("{} is not a number", show(field))
    }
}

/// `digits,digits` somewhere in the field, and nothing but a number once the comma is a point.
fn looks_like_decimal_comma(field: &[u8]) -> bool {
    let Some(p) = field.iter().position(|&b| b == b',') else {
        return false;
    };
    let digit_before = p > 0 && field[p - 1].is_ascii_digit();
    let digit_after = field.get(p + 1).is_some_and(|b| b.is_ascii_digit());
    let mut dotted = field.to_vec();
    dotted[p] = b'.';
    digit_before && digit_after && fast_float2::parse::<f64, _>(&dotted).is_ok()
}

/// A field or line shown in a message: quoted, lossy UTF-8, at most 40 characters.
pub(crate) fn show(bytes: &[u8]) -> String {
    let text = String::from_utf8_lossy(&bytes[..bytes.len().min(40)]).into_owned();
    if bytes.len() > 40 {
        format!("{text:?}...")
    } else {
        format!("{text:?}")
    }
}

// ---------------------------------------------------------------------------------------------
// A last line cut short.
//
// A copy that stalls (longer than the daemon's `settle`) can leave a text file ending inside
// its last line. A line that ends with a line end is complete; one without is complete only as
// far as can be told: many tools end the last line without one. So the last line, when no line
// end follows it, is refused as cut when it has fewer fields than the line before it, or when
// its last field has fewer digits after the decimal point than that field has on every line
// before (at least [`FIXED_DIGITS_MIN_LINES`] of them, all with the same number: an export with
// a fixed number of decimals, which never writes fewer). Undecidable, and read as it is: a cut
// that leaves a field with as many digits (`12.34` of `12.345` where the digits vary), a file of
// one line, a cut exactly at a line end (a lost line).

/// Lines that must agree on the digits after the decimal point of their last field before a
/// last line with fewer is taken for cut. An export that writes the shortest form of each
/// number (not a fixed number of decimals) drops a trailing zero on about one line in ten, so
/// the chance that 100 such lines all agree is below 1e-4.
pub(crate) const FIXED_DIGITS_MIN_LINES: u64 = 100;

/// The digits after the decimal point of a plain decimal number (`-12.345` → 3, `7` → 0);
/// `None` for anything else (an exponent, an empty or cut field like `-`, text).
fn decimals(field: &[u8]) -> Option<u32> {
    let body = match field.first() {
        Some(b'-' | b'+') => &field[1..],
        _ => field,
    };
    let (int, frac) = match memchr::memchr(b'.', body) {
        Some(p) => (&body[..p], &body[p + 1..]),
        None => (body, &body[body.len()..]),
    };
    let digits = |s: &[u8]| s.iter().all(u8::is_ascii_digit);
    (!int.is_empty() && digits(int) && digits(frac)).then_some(frac.len() as u32)
}

/// The digits after the decimal point of the last field of every data line so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
enum Digits {
    /// No data line yet.
    #[default]
    Unseen,
    /// Every line has this many.
    Fixed(u32),
    /// They differ (or a field is not a plain decimal).
    Mixed,
}

impl Digits {
    fn then(self, later: Digits) -> Digits {
        match (self, later) {
            (Digits::Unseen, d) | (d, Digits::Unseen) => d,
            (Digits::Fixed(a), Digits::Fixed(b)) if a == b => Digits::Fixed(a),
            _ => Digits::Mixed,
        }
    }
}

/// The last field of a (trimmed) point line.
pub(crate) fn last_token(t: &[u8]) -> &[u8] {
    match t.iter().rposition(|&b| b == b' ' || b == b'\t') {
        Some(p) => &t[p + 1..],
        None => t,
    }
}

/// What the data lines of a text file looked like so far, for telling a cut last line.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct LineShape {
    /// Fields of the last data line.
    width: Option<usize>,
    /// The digits of every data line's last field.
    digits: Digits,
    /// Data lines seen.
    lines: u64,
}

impl LineShape {
    /// Notes a data line of `width` fields whose last field is `last`.
    #[inline]
    pub(crate) fn note(&mut self, width: usize, last: &[u8]) {
        self.note_last(last);
        self.width = Some(width);
    }

    /// Notes a data line's last field (its width is noted apart, see [`LineShape::then`]).
    #[inline]
    fn note_last(&mut self, last: &[u8]) {
        let d = decimals(last).map_or(Digits::Mixed, Digits::Fixed);
        self.digits = self.digits.then(d);
        self.lines += 1;
    }

    /// This shape followed by the lines of `later`.
    fn then(self, later: LineShape) -> LineShape {
        LineShape {
            width: later.width.or(self.width),
            digits: self.digits.then(later.digits),
            lines: self.lines + later.lines,
        }
    }

    /// Why a last line of `width` fields whose last field is `last`, with no line end after
    /// it, looks cut short after the lines noted so far; `None` when it looks complete.
    pub(crate) fn cut(&self, width: usize, last: &[u8]) -> Option<String> {
        const END: &str =
            "the file ends inside this line, with no line end after it (an interrupted copy?)";
        if let Some(before) = self.width
            && width < before
        {
            return Some(format!(
                "{END}: it has {width} fields where the line before has {before}"
            ));
        }
        if let Digits::Fixed(d) = self.digits
            && self.lines >= FIXED_DIGITS_MIN_LINES
            && decimals(last).is_none_or(|k| k < d)
        {
            let digits = |k: u32| format!("{k} digit{}", if k == 1 { "" } else { "s" });
            return Some(format!(
                "{END}: its last field {} has {} where that field has {} after the decimal point on all {} lines before",
                show(last),
                match decimals(last) {
                    Some(k) => format!("{} after the decimal point", digits(k)),
                    None => "no number".to_string(),
                },
                digits(d),
                self.lines
            ));
        }
        None
    }
}

// ---------------------------------------------------------------------------------------------
// Delimited-text reader.

/// How fields are separated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Sep {
    /// Runs of spaces and tabs.
    Whitespace,
    /// A comma, with optional spaces around it.
    Comma,
    /// A semicolon, with optional spaces around it.
    Semicolon,
}

impl Sep {
    fn name(self) -> &'static str {
        match self {
            Sep::Whitespace => "spaces/tabs",
            Sep::Comma => "comma",
            Sep::Semicolon => "semicolon",
        }
    }
}

/// The fields of one line.
struct Fields<'a> {
    rest: &'a [u8],
    sep: Sep,
    done: bool,
}

impl<'a> Fields<'a> {
    #[inline]
    fn new(line: &'a [u8], sep: Sep) -> Self {
        Self {
            rest: line,
            sep,
            done: false,
        }
    }
}

impl<'a> Iterator for Fields<'a> {
    type Item = &'a [u8];

    #[inline]
    fn next(&mut self) -> Option<&'a [u8]> {
        if self.done {
            return None;
        }
        match self.sep {
            Sep::Whitespace => {
                let start = self.rest.iter().position(|&b| b != b' ' && b != b'\t')?;
                let rest = &self.rest[start..];
                let len = rest
                    .iter()
                    .position(|&b| b == b' ' || b == b'\t')
                    .unwrap_or(rest.len());
                self.rest = &rest[len..];
                Some(&rest[..len])
            }
            Sep::Comma | Sep::Semicolon => {
                let byte = if self.sep == Sep::Comma { b',' } else { b';' };
                let field = match memchr::memchr(byte, self.rest) {
                    Some(p) => {
                        let f = &self.rest[..p];
                        self.rest = &self.rest[p + 1..];
                        f
                    }
                    None => {
                        self.done = true;
                        self.rest
                    }
                };
                Some(unquote(trim(field)))
            }
        }
    }
}

/// A field without surrounding double quotes.
#[inline]
fn unquote(f: &[u8]) -> &[u8] {
    if f.len() >= 2 && f[0] == b'"' && f[f.len() - 1] == b'"' {
        &f[1..f.len() - 1]
    } else {
        f
    }
}

/// Where x, y and z are on a line.
#[derive(Debug, Clone, Copy)]
struct Layout {
    sep: Sep,
    /// Zero-based columns of x, y, z.
    cols: [usize; 3],
    /// Fields a line needs: the largest column + 1.
    need: usize,
}

/// Streaming reader of delimited-text points.
#[derive(Debug)]
pub struct AsciiSource {
    info: SourceInfo,
    blocks: TextBlocks,
    layout: Layout,
    /// Parsed points of the current block not yet handed out.
    pending: Vec<[f64; 3]>,
    pending_pos: usize,
    /// Index in the file of the next point to be parsed (for non-finite errors).
    next_index: u64,
    /// The data lines parsed so far, for telling a last line cut short.
    shape: LineShape,
    done: bool,
}

impl AsciiSource {
    /// Opens the file, detects the separator and a header line, and picks the x, y, z columns:
    /// `xyz_columns` (zero-based) if given, else the header's `x`/`y`/`z` columns, else the first
    /// three.
    pub fn open(path: &Path, xyz_columns: Option<[usize; 3]>) -> Result<Self, CloudError> {
        let mut blocks = TextBlocks::open_at(path, Format::Ascii, 0, 1)?;
        let first_line = blocks.line + 1;
        blocks.fill()?;
        let (layout, skip_lines) =
            detect_layout(&blocks, blocks.current(), first_line, xyz_columns)?;
        for _ in 0..skip_lines {
            blocks.next_line()?;
        }
        let info = SourceInfo {
            path: path.to_path_buf(),
            format: Format::Ascii,
            declared_points: None,
            scans: vec![ScanInfo::default()],
            acquired_at: None,
        };
        Ok(Self {
            info,
            blocks,
            layout,
            pending: Vec::new(),
            pending_pos: 0,
            next_index: 0,
            shape: LineShape::default(),
            done: false,
        })
    }

    /// Parses the next block into `pending`. Returns `false` at the end of the file.
    fn refill(&mut self) -> Result<bool, CloudError> {
        self.pending.clear();
        self.pending_pos = 0;
        let layout = self.layout;
        let base_line = self.blocks.line;
        let Some(block) = self.blocks.take_block()? else {
            return Ok(false);
        };
        let threads = rayon::current_num_threads();
        let mut lines_total = 0u64;
        let mut failure: Option<(u64, String)> = None;
        // A block without a line end at its end is the file's last line, alone (see
        // `TextBlocks::load`): refused when it looks cut short.
        let tail = trim(strip_cr(block));
        let cut = if block.ends_with(b"\n") || tail.is_empty() || is_comment(tail) {
            None
        } else {
            self.shape.cut(
                Fields::new(tail, layout.sep).count(),
                last_field(tail, layout.sep),
            )
        };
        if let Some(why) = cut {
            failure = Some((0, why));
        } else if block.len() < PARALLEL_MIN_BYTES || threads < 2 {
            let mut shape = LineShape::default();
            match parse_lines(block, &layout, &mut self.pending, &mut shape) {
                Ok(n) => {
                    lines_total = n;
                    self.shape = self.shape.then(shape);
                }
                Err(e) => failure = Some(e),
            }
        } else {
            // Two pieces per thread balance uneven lines; each piece ends at a line end.
            let pieces = split_at_lines(block, threads * 2);
            let results: Vec<_> = pieces
                .par_iter()
                .map(|piece| {
                    let mut out = Vec::with_capacity(piece.len() / 24);
                    let mut shape = LineShape::default();
                    parse_lines(piece, &layout, &mut out, &mut shape).map(|n| (out, n, shape))
                })
                .collect();
            for r in results {
                match r {
                    Ok((pts, n, shape)) => {
                        self.pending.extend_from_slice(&pts);
                        lines_total += n;
                        self.shape = self.shape.then(shape);
                    }
                    Err((rel, msg)) => {
                        failure = Some((lines_total + rel, msg));
                        break;
                    }
                }
            }
        }
        if let Some((rel, msg)) = failure {
            self.done = true;
            return Err(self.blocks.error_at(base_line + rel + 1, msg));
        }
        self.blocks.line = base_line + lines_total;
        for (i, p) in self.pending.iter().enumerate() {
            check_finite(self.blocks.path(), self.next_index + i as u64, *p).inspect_err(|_| {
                self.done = true;
            })?;
        }
        self.next_index += self.pending.len() as u64;
        Ok(true)
    }
}

impl PointSource for AsciiSource {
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
        chunk.scan = 0;
        while self.pending_pos == self.pending.len() {
            if self.done {
                return Ok(false);
            }
            if !self.refill()? {
                self.done = true;
                return Ok(false);
            }
        }
        let end = (self.pending_pos + max_points.max(1)).min(self.pending.len());
        chunk
            .xyz
            .extend_from_slice(&self.pending[self.pending_pos..end]);
        self.pending_pos = end;
        Ok(true)
    }
}

/// Cuts `block` (whole lines) into about `n` pieces, each ending at a line end.
fn split_at_lines(block: &[u8], n: usize) -> Vec<&[u8]> {
    let mut pieces = Vec::with_capacity(n);
    let step = block.len().div_ceil(n.max(1)).max(1);
    let mut start = 0;
    while start < block.len() {
        let target = (start + step).min(block.len());
        let end = if target >= block.len() {
            block.len()
        } else {
            match memchr::memchr(b'\n', &block[target..]) {
                Some(p) => target + p + 1,
                None => block.len(),
            }
        };
        pieces.push(&block[start..end]);
        start = end;
    }
    pieces
}

/// The last field of a (trimmed) line.
#[inline]
fn last_field(t: &[u8], sep: Sep) -> &[u8] {
    match sep {
        Sep::Whitespace => match t.iter().rposition(|&b| b == b' ' || b == b'\t') {
            Some(p) => &t[p + 1..],
            None => t,
        },
        Sep::Comma | Sep::Semicolon => {
            let byte = if sep == Sep::Comma { b',' } else { b';' };
            match memchr::memrchr(byte, t) {
                Some(p) => unquote(trim(&t[p + 1..])),
                None => unquote(t),
            }
        }
    }
}

/// Parses whole lines into `out`, noting their shape in `shape` (see [`LineShape`]). Returns
/// the number of lines seen, or the 0-based line index within `data` and the reason of the
/// first bad line.
fn parse_lines(
    data: &[u8],
    layout: &Layout,
    out: &mut Vec<[f64; 3]>,
    shape: &mut LineShape,
) -> Result<u64, (u64, String)> {
    let mut rest = data;
    let mut n = 0u64;
    // The last data line, whose width is noted at the end (counting every line's fields would
    // cost more than their numbers).
    let mut last_line: Option<&[u8]> = None;
    // Which of x, y, z each column up to `need` feeds (bit 0 = x, 1 = y, 2 = z).
    let mut roles = [0u8; 64];
    let direct = layout.need <= roles.len();
    if direct {
        for (k, &c) in layout.cols.iter().enumerate() {
            roles[c] |= 1 << k;
        }
    }
    while !rest.is_empty() {
        let (raw, next) = match memchr::memchr(b'\n', rest) {
            Some(p) => (&rest[..p], &rest[p + 1..]),
            None => (rest, &rest[rest.len()..]),
        };
        rest = next;
        n += 1;
        if raw.len() > MAX_LINE_BYTES {
            return Err((
                n - 1,
                format!(
                    "line is {} bytes long, more than the {MAX_LINE_BYTES} accepted",
                    raw.len()
                ),
            ));
        }
        let line = strip_cr(raw);
        let t = trim(line);
        if t.is_empty() || is_comment(t) {
            continue;
        }
        let mut p = [0.0f64; 3];
        let mut found = 0usize;
        for (i, field) in Fields::new(t, layout.sep).enumerate() {
            if i >= layout.need {
                break;
            }
            found = i + 1;
            let role = if direct {
                roles[i]
            } else {
                layout
                    .cols
                    .iter()
                    .enumerate()
                    .fold(0u8, |acc, (k, &c)| if c == i { acc | 1 << k } else { acc })
            };
            if role == 0 {
                continue;
            }
            let v = parse_number(field).map_err(|m| (n - 1, format!("column {}: {m}", i + 1)))?;
            for k in 0..3 {
                if role & (1 << k) != 0 {
                    p[k] = v;
                }
            }
        }
        if found < layout.need {
            return Err((
                n - 1,
                format!(
                    "expected at least {} columns separated by {}, found {found}",
                    layout.need,
                    layout.sep.name()
                ),
            ));
        }
        out.push(p);
        shape.note_last(last_field(t, layout.sep));
        last_line = Some(t);
    }
    if let Some(t) = last_line {
        shape.width = Some(Fields::new(t, layout.sep).count());
    }
    Ok(n)
}

/// Looks at the first lines of `head` (line `first_line` onwards) and decides the separator, the
/// header and the columns. Returns the layout and how many lines to skip before the data (the
/// header and what precedes it).
fn detect_layout(
    blocks: &TextBlocks,
    head: &[u8],
    first_line: u64,
    xyz_columns: Option<[usize; 3]>,
) -> Result<(Layout, u64), CloudError> {
    // The first data-looking lines (not blank, not comments), with their numbers; and a leading
    // comment that may name the columns (CloudCompare writes `//X,Y,Z,R,G,B`).
    let mut sample: Vec<(u64, &[u8])> = Vec::new();
    let mut comment_names: Option<&[u8]> = None;
    for (line_no, raw) in (first_line..).zip(head.split(|&b| b == b'\n')) {
        if sample.len() >= SAMPLE_LINES {
            break;
        }
        let t = trim(strip_cr(raw));
        if !t.is_empty() {
            if is_comment(t) {
                if sample.is_empty() && comment_names.is_none() {
                    comment_names = Some(t);
                }
            } else {
                sample.push((line_no, t));
            }
        }
    }
    let default_cols = xyz_columns.unwrap_or([0, 1, 2]);
    let layout_of = |sep, cols: [usize; 3]| Layout {
        sep,
        cols,
        need: cols.iter().copied().max().unwrap_or(0).saturating_add(1),
    };
    let Some(&(first_no, first)) = sample.first() else {
        // No data at all: an empty (or comment-only) file has no points.
        return Ok((layout_of(Sep::Whitespace, default_cols), 0));
    };
    let data_lines: Vec<(u64, &[u8])> = if sample.len() > 1 {
        sample[1..].to_vec()
    } else {
        sample.clone()
    };
    let sep = detect_sep(blocks, &data_lines)?;
    let is_number = |f: &[u8]| fast_float2::parse::<f64, _>(f).is_ok();
    // The first line is a header if it has text where the data has numbers (a text column
    // present in every line, like a class name, does not make it one).
    let first_numeric = match sample.get(1) {
        Some(&(_, second)) => !Fields::new(first, sep)
            .zip(Fields::new(second, sep))
            .any(|(a, b)| !a.is_empty() && !is_number(a) && is_number(b)),
        None => Fields::new(first, sep).all(|f| f.is_empty() || is_number(f)),
    };
    // A single integer followed by wider lines is a point count (PTS-style), not data.
    let count_line = first_numeric
        && sample.len() > 1
        && Fields::new(first, sep).count() == 1
        && first.iter().all(u8::is_ascii_digit)
        && Fields::new(sample[1].1, sep).count() >= 3;
    let header = if first_numeric { None } else { Some(first) };
    let skip = if header.is_some() || count_line {
        first_no - first_line + 1
    } else {
        0
    };
    if header.is_some() {
        // `1,5;2,5;3,5` over `1.5;2.5;3.5` lines is a bad line, not a header.
        check_decimal_comma(blocks, sep, &sample[..1])?;
    }
    let names = header.or(comment_names);
    let cols = match (xyz_columns, names.and_then(|h| named_columns(h, sep))) {
        (Some(c), _) => c,
        (None, Some(c)) => c,
        (None, None) => [0, 1, 2],
    };
    Ok((layout_of(sep, cols), skip))
}

/// The separator used by the sample data lines: the one that splits most of them into at least
/// three numbers (semicolon, then comma, then whitespace on a tie), so stray bytes further down
/// do not decide it. If none does, a decimal comma is the likely cause and is reported.
fn detect_sep(blocks: &TextBlocks, lines: &[(u64, &[u8])]) -> Result<Sep, CloudError> {
    let score = |sep: Sep| {
        lines
            .iter()
            .filter(|(_, l)| {
                Fields::new(l, sep)
                    .filter(|f| fast_float2::parse::<f64, _>(f).is_ok())
                    .nth(2)
                    .is_some()
            })
            .count()
    };
    let mut best = (0, Sep::Whitespace);
    for sep in [Sep::Semicolon, Sep::Comma, Sep::Whitespace] {
        let s = score(sep);
        if s > best.0 {
            best = (s, sep);
        }
    }
    if best.0 > 0 {
        return Ok(best.1);
    }
    // No separator gives numbers: say why if it is a decimal comma (`1,5 2,5 3,5`, `1,5;2,5`).
    for &(no, l) in lines {
        for sep in [Sep::Semicolon, Sep::Whitespace] {
            if let Some(f) = Fields::new(l, sep).find(|f| looks_like_decimal_comma(f)) {
                return Err(blocks.error_at(
                    no,
                    format!(
                        "{} uses a decimal comma in {}: decimal commas are not supported, export with a decimal point",
                        show(f),
                        show(l)
                    ),
                ));
            }
        }
    }
    // Nothing numeric: the parser reports the first bad line with its reason.
    Ok(if lines.iter().any(|(_, l)| l.contains(&b';')) {
        Sep::Semicolon
    } else if lines.iter().any(|(_, l)| l.contains(&b',')) {
        Sep::Comma
    } else {
        Sep::Whitespace
    })
}

/// With semicolon or whitespace separators, a comma inside a numeric field is a decimal comma.
fn check_decimal_comma(
    blocks: &TextBlocks,
    sep: Sep,
    lines: &[(u64, &[u8])],
) -> Result<(), CloudError> {
    if sep == Sep::Comma {
        return Ok(());
    }
    for &(no, l) in lines {
        if let Some(f) = Fields::new(l, sep).find(|f| looks_like_decimal_comma(f)) {
            return Err(blocks.error_at(
                no,
                format!(
                    "{} uses a decimal comma: decimal commas are not supported, export with a decimal point",
                    show(f)
                ),
            ));
        }
    }
    Ok(())
}

/// The x, y, z columns a header line names, if it names all three.
fn named_columns(header: &[u8], sep: Sep) -> Option<[usize; 3]> {
    let header = header.trim_ascii_start();
    let header = header
        .strip_prefix(b"//")
        .or_else(|| header.strip_prefix(b"#"))
        .unwrap_or(header);
    // A header may use another separator than the data (`ID X Y Z` over comma data is rare, but
    // a `//X,Y,Z` comment over space-separated data is common): try the data's first.
    for s in [sep, Sep::Comma, Sep::Semicolon, Sep::Whitespace] {
        let mut cols = [None; 3];
        for (i, name) in Fields::new(header, s).enumerate() {
            let name = unquote(trim(name));
            for (k, want) in [b"x", b"y", b"z"].iter().enumerate() {
                if name.eq_ignore_ascii_case(*want) && cols[k].is_none() {
                    cols[k] = Some(i);
                }
            }
        }
        if let [Some(x), Some(y), Some(z)] = cols {
            return Some([x, y, z]);
        }
    }
    None
}

// ---------------------------------------------------------------------------------------------
// Writers.

/// Why a point file could not be written.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    /// The operating system refused or failed a write.
    #[error("cannot write {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A point to be written has a NaN or infinite coordinate.
    #[error("cannot write {}: point {index} has a non-finite coordinate ({x}, {y}, {z})", path.display())]
    NonFinite {
        /// The file.
        path: PathBuf,
        /// Zero-based index of the point in the input.
        index: u64,
        /// The coordinates given.
        x: f64,
        /// The coordinates given.
        y: f64,
        /// The coordinates given.
        z: f64,
    },
}

impl WriteError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        WriteError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    pub(crate) fn check(path: &Path, index: u64, p: [f64; 3]) -> Result<(), Self> {
        if p.iter().all(|v| v.is_finite()) {
            Ok(())
        } else {
            Err(WriteError::NonFinite {
                path: path.to_path_buf(),
                index,
                x: p[0],
                y: p[1],
                z: p[2],
            })
        }
    }
}

/// The separator [`write()`] puts between x, y and z.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Separator {
    /// One space (`.xyz`).
    #[default]
    Space,
    /// One tab.
    Tab,
    /// A comma (`.csv`).
    Comma,
    /// A semicolon.
    Semicolon,
}

impl Separator {
    /// The separator's byte.
    pub fn byte(self) -> u8 {
        match self {
            Separator::Space => b' ',
            Separator::Tab => b'\t',
            Separator::Comma => b',',
            Separator::Semicolon => b';',
        }
    }
}

/// Buffer size of the writers: large writes, few system calls.
pub(crate) const WRITE_BUFFER_BYTES: usize = 1 << 20;

/// Writes `points` as text, one `x<sep>y<sep>z` line each (`\n` line ends, no header), with
/// `decimals` digits after the decimal point (4 is the usual export for coordinates in metres:
/// 0.1 mm, below any scanner's noise; use 6 or more for coordinates in kilometres or degrees).
/// Returns the number of points written. A non-finite coordinate stops the write with
/// [`WriteError::NonFinite`] (the partial file is left behind).
pub fn write(
    path: &Path,
    points: impl IntoIterator<Item = [f64; 3]>,
    sep: Separator,
    decimals: usize,
) -> Result<u64, WriteError> {
    let file = File::create(path).map_err(|e| WriteError::io(path, e))?;
    let mut w = std::io::BufWriter::with_capacity(WRITE_BUFFER_BYTES, file);
    let n = write_lines(&mut w, path, points, sep.byte(), decimals)?;
    w.flush().map_err(|e| WriteError::io(path, e))?;
    Ok(n)
}

/// Writes `x<sep>y<sep>z\n` lines to `w`; shared with the PTS writer.
pub(crate) fn write_lines(
    w: &mut impl Write,
    path: &Path,
    points: impl IntoIterator<Item = [f64; 3]>,
    sep: u8,
    decimals: usize,
) -> Result<u64, WriteError> {
    let sep = sep as char;
    let mut n = 0u64;
    for p in points {
        WriteError::check(path, n, p)?;
        writeln!(
            w,
            "{:.d$}{sep}{:.d$}{sep}{:.d$}",
            p[0],
            p[1],
            p[2],
            d = decimals
        )
        .map_err(|e| WriteError::io(path, e))?;
        n += 1;
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout(sep: Sep, cols: [usize; 3]) -> Layout {
        Layout {
            sep,
            cols,
            need: cols.iter().copied().max().unwrap_or(0).saturating_add(1),
        }
    }

    #[test]
    fn fields_split_each_separator() {
        let f: Vec<&[u8]> = Fields::new(b" 1\t 2  3 ", Sep::Whitespace).collect();
        assert_eq!(f, vec![&b"1"[..], b"2", b"3"]);
        let f: Vec<&[u8]> = Fields::new(b"1, \"2\" ,,3", Sep::Comma).collect();
        assert_eq!(f, vec![&b"1"[..], b"2", b"", b"3"]);
        let f: Vec<&[u8]> = Fields::new(b"1;2", Sep::Semicolon).collect();
        assert_eq!(f, vec![&b"1"[..], b"2"]);
    }

    #[test]
    fn parse_lines_maps_columns_and_counts_lines() {
        let mut out = Vec::new();
        let n = parse_lines(
            b"9 1 2 3\r\n# c\n\n8 4 5 6",
            &layout(Sep::Whitespace, [3, 1, 2]),
            &mut out,
            &mut LineShape::default(),
        )
        .unwrap();
        assert_eq!(n, 4);
        assert_eq!(out, vec![[3.0, 1.0, 2.0], [6.0, 4.0, 5.0]]);
    }

    #[test]
    fn parse_lines_reports_the_bad_line() {
        let mut out = Vec::new();
        let e = parse_lines(
            b"1 2 3\n1 2\n",
            &layout(Sep::Whitespace, [0, 1, 2]),
            &mut out,
            &mut LineShape::default(),
        )
        .unwrap_err();
        assert_eq!(e.0, 1);
        assert!(e.1.contains("at least 3 columns"), "{}", e.1);
        let e = parse_lines(
            b"1 2,5 3\n",
            &layout(Sep::Whitespace, [0, 1, 2]),
            &mut out,
            &mut LineShape::default(),
        )
        .unwrap_err();
        assert!(e.1.contains("decimal comma"), "{}", e.1);
    }

    #[test]
    fn split_keeps_every_byte_in_order() {
        let block = b"1 2 3\n4 5 6\n7 8 9\n10 11 12\n";
        for n in 1..8 {
            let pieces = split_at_lines(block, n);
            assert_eq!(pieces.concat(), block.to_vec());
            assert!(pieces.iter().all(|p| p.ends_with(b"\n")));
        }
    }

    #[test]
    fn header_names_pick_columns() {
        assert_eq!(
            named_columns(b"ID X Y Z Range Theta Phi", Sep::Whitespace),
            Some([1, 2, 3])
        );
        assert_eq!(
            named_columns(b"\"Z\",\"Y\",\"X\"", Sep::Comma),
            Some([2, 1, 0])
        );
        assert_eq!(
            named_columns(b"//X,Y,Z,R,G,B", Sep::Whitespace),
            Some([0, 1, 2])
        );
        assert_eq!(named_columns(b"a b c", Sep::Whitespace), None);
    }

    #[test]
    fn decimal_comma_is_recognised() {
        assert!(looks_like_decimal_comma(b"1,234"));
        assert!(!looks_like_decimal_comma(b"1.0,"));
        assert!(!looks_like_decimal_comma(b"abc,def"));
    }
}
