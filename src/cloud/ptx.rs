//! Leica PTX reader and writer.
//!
//! In: a `.ptx` text file of one or more scans. Each scan is a header of ten lines (columns,
//! rows, scanner position, three scanner axes, a 4×4 transformation matrix) followed by
//! columns × rows point lines `x y z intensity [r g b]` in the scanner's local frame. Out: a
//! [`PtxSource`] that streams the points with each scan's matrix applied, one scan after the
//! other; its [`SourceInfo`] lists every scan with its declared point count and scanner origin.
//!
//! # Conventions
//! - The matrix is written as Leica writes it, for row vectors: `[x' y' z' 1] = [x y z 1] · M`,
//!   so its last row is the translation and row `i` is where local axis `i` points. The sample
//!   files confirm it: their last column is `0 0 0 1`, their last row is the scanner position,
//!   and the three axis lines of the header equal the matrix's first three rows.
//! - Lines `0 0 0 ...` (all three coordinates exactly zero before the transform) are cells
//!   without a return and are skipped.
//! - The scanner origin: Leica writes the scanner's registered (world) position in the header,
//!   which is then the matrix's translation, the image of the local origin. When the header
//!   position equals the translation (within 1 mm) it is the origin. Otherwise the header
//!   position is taken as local and transformed like a point: this covers files whose matrix is
//!   the identity and whose points and header position are already registered, and files whose
//!   header holds the unregistered position (0 0 0) with the registration in the matrix. A
//!   transformed position that overflows to infinity is an error, like any non-finite number
//!   in the header.
//!
//! # Defences against bad files
//! - Lines are read with a bound of [`MAX_LINE_BYTES`]: a longer line (say a 5 MB line of
//!   garbage) is an error, never read whole into memory. CRLF line endings are accepted.
//! - Every header number is validated (whole numbers for the grid, finite numbers for the
//!   pose, an affine and invertible matrix). A scan's point count must fit in the bytes left in
//!   the file at [`MIN_POINT_LINE_BYTES`] a line.
//! - Opening reads the whole file once to find every scan (the structure is checked there:
//!   truncation, lying counts), so [`SourceInfo::scans`] is complete before the first point;
//!   reading then parses it a second time. At most [`MAX_SCANS`] scans per file.

use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::path::Path;

use super::ascii::{LineShape, last_token};
use super::e57::{WriterScan, part_path};
use super::{CloudError, Format, PointChunk, PointSource, ScanInfo, SourceInfo, check_finite};

/// Longest line accepted, bytes, without its line ending. A PTX point line is under 100 bytes;
/// 4 KiB leaves room for any number formatting while bounding memory.
pub const MAX_LINE_BYTES: usize = 4096;
/// Fewest bytes a point line can take: `0 0 0 0` and a newline. Used to check declared counts
/// against the file size.
pub const MIN_POINT_LINE_BYTES: u64 = 8;
/// Most scans accepted in one file (each costs a few hundred bytes of bookkeeping at open).
pub const MAX_SCANS: usize = 65_536;
/// Read buffer, bytes: large enough to amortise system calls, holds many maximal lines.
const BUFFER_BYTES: usize = 256 * 1024;
/// Tolerance when comparing the header's scanner position with the matrix translation, metres:
/// Leica prints both with 6 decimals, so equal values agree to 1 µm; 1 mm is generous.
const ORIGIN_MATCH_M: f64 = 1e-3;

/// Why a line could not be read.
enum LineError {
    Io(std::io::Error),
    TooLong,
}

/// Reads lines with a length bound, from a buffer it owns (no allocation per line).
struct LineReader<R> {
    inner: R,
    buf: Vec<u8>,
    start: usize,
    end: usize,
    /// File offset of `buf[0]`.
    base: u64,
    eof: bool,
    /// Number of lines returned so far (the 1-based number of the last line).
    line_no: u64,
}

impl<R: Read> LineReader<R> {
    fn new(inner: R) -> Self {
        Self {
            inner,
            buf: vec![0; BUFFER_BYTES],
            start: 0,
            end: 0,
            base: 0,
            eof: false,
            line_no: 0,
        }
    }

    /// Bytes consumed so far (offset of the next line).
    fn offset(&self) -> u64 {
        self.base + self.start as u64
    }

    /// The next line without its `\n` or `\r\n`, or `None` at the end of the file.
    fn next_line(&mut self) -> Result<Option<&[u8]>, LineError> {
        Ok(self.next_line_end()?.map(|(line, _)| line))
    }

    /// [`LineReader::next_line`], and whether a line end followed it (`false`: the file ends
    /// inside it).
    fn next_line_end(&mut self) -> Result<Option<(&[u8], bool)>, LineError> {
        let (s, e, ended) = loop {
            let pending = &self.buf[self.start..self.end];
            if let Some(i) = pending.iter().position(|&b| b == b'\n') {
                let s = self.start;
                self.start = s + i + 1;
                break (s, s + i, true);
            }
            if pending.len() > MAX_LINE_BYTES + 1 {
                return Err(LineError::TooLong);
            }
            if self.eof {
                if pending.is_empty() {
                    return Ok(None);
                }
                let s = self.start;
                self.start = self.end;
                break (s, self.end, false);
            }
            if self.start > 0 {
                self.buf.copy_within(self.start..self.end, 0);
                self.base += self.start as u64;
                self.end -= self.start;
                self.start = 0;
            }
            match self.inner.read(&mut self.buf[self.end..]) {
                Ok(0) => self.eof = true,
                Ok(n) => self.end += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(LineError::Io(e)),
            }
        };
        self.line_no += 1;
        let e = if e > s && self.buf[e - 1] == b'\r' {
            e - 1
        } else {
            e
        };
        if e - s > MAX_LINE_BYTES {
            return Err(LineError::TooLong);
        }
        Ok(Some((&self.buf[s..e], ended)))
    }
}

/// One scan's header, as validated at open.
#[derive(Debug, Clone)]
struct ScanHeader {
    cols: u64,
    rows: u64,
    /// Point lines that follow (`cols × rows`).
    cells: u64,
    /// Row-vector matrix: rows 0–2 rotation/scale, row 3 translation.
    matrix: [[f64; 4]; 4],
    origin: [f64; 3],
}

/// Applies the row-vector transform: `p'_j = Σ_i p_i M[i][j] + M[3][j]`.
#[inline]
fn transform(m: &[[f64; 4]; 4], p: [f64; 3]) -> [f64; 3] {
    let mut out = [0.0; 3];
    for j in 0..3 {
        out[j] = p[0] * m[0][j] + p[1] * m[1][j] + p[2] * m[2][j] + m[3][j];
    }
    out
}

/// Shortens a line for an error message (it may be up to 4 KiB of garbage).
fn excerpt(line: &[u8]) -> String {
    let s = String::from_utf8_lossy(&line[..line.len().min(40)]).into_owned();
    if line.len() > 40 {
        format!("{s}...")
    } else {
        s
    }
}

/// The error for a line that could not be read.
fn line_error(path: &Path, n: u64, e: LineError) -> CloudError {
    match e {
        LineError::Io(e) => CloudError::io(path, e),
        LineError::TooLong => CloudError::invalid(
            path,
            Format::Ptx,
            format!("line {n} is longer than {MAX_LINE_BYTES} bytes (not a PTX file, or corrupt)"),
        ),
    }
}

/// Parses point line `n` (the file's `index`-th point line): `x y z intensity [r g b]`.
/// Returns the local coordinates (the intensity and colours are checked, not kept). `shape`:
/// the point lines so far, for telling a last line (`ended` false: no line end after it) cut
/// short; this line is noted in it.
fn parse_point(
    path: &Path,
    n: u64,
    (line, ended): (&[u8], bool),
    index: u64,
    shape: &mut LineShape,
) -> Result<[f64; 3], CloudError> {
    let bad = |reason: String| {
        CloudError::invalid(
            path,
            Format::Ptx,
            format!("line {n}: point {index}: {reason}"),
        )
    };
    let text = std::str::from_utf8(line).map_err(|_| bad("the line is not text".into()))?;
    let t = text.trim_ascii().as_bytes();
    // The count of lines cannot tell a last line cut short: its shape can (see `LineShape`),
    // by the digits of its last field only. A line has 4 or 7 fields, either is valid, and a
    // cut that leaves 4 of 7 leaves the point whole (5 or 6 are refused below), so the
    // widths are not compared: every line is noted as of width 0.
    let last = last_token(t);
    if !ended && let Some(why) = shape.cut(0, last) {
        return Err(bad(why));
    }
    let mut xyz = [0.0; 3];
    let mut count = 0usize;
    for f in text.split_ascii_whitespace() {
        if count == 7 {
            count += 1;
            break;
        }
        let v: f64 = f
            .parse()
            .map_err(|_| bad(format!("{:?} is not a number", excerpt(f.as_bytes()))))?;
        if count < 3 {
            xyz[count] = v;
        } else if !v.is_finite() {
            return Err(bad(format!(
                "intensity or colour {f} is not a finite number"
            )));
        }
        count += 1;
    }
    if count != 4 && count != 7 {
        let found = if count > 7 {
            "more than 7".to_string()
        } else {
            count.to_string()
        };
        return Err(bad(format!(
            "expected 4 or 7 numbers (x y z intensity [r g b]), found {found}: {:?}",
            excerpt(line)
        )));
    }
    check_finite(path, index, xyz)?;
    shape.note(0, last);
    Ok(xyz)
}

/// The PTX parser's state shared by the structure pass and the reading pass.
struct Parser {
    path: std::path::PathBuf,
    reader: LineReader<File>,
    file_len: u64,
}

impl Parser {
    fn open(path: &Path) -> Result<Self, CloudError> {
        let file = File::open(path).map_err(|e| CloudError::io(path, e))?;
        let file_len = file.metadata().map_err(|e| CloudError::io(path, e))?.len();
        Ok(Self {
            path: path.to_path_buf(),
            reader: LineReader::new(file),
            file_len,
        })
    }

    fn bad(&self, line: u64, reason: impl std::fmt::Display) -> CloudError {
        CloudError::invalid(&self.path, Format::Ptx, format!("line {line}: {reason}"))
    }

    /// The next line, or `None` at the end; errors name the line.
    fn line(&mut self) -> Result<Option<&[u8]>, CloudError> {
        let next = self.reader.line_no + 1;
        self.reader
            .next_line()
            .map_err(|e| line_error(&self.path, next, e))
    }

    /// A line that must exist (`what` says what was expected there).
    fn required_line(&mut self, what: &str) -> Result<&[u8], CloudError> {
        let next = self.reader.line_no + 1;
        let path = self.path.clone();
        match self.line()? {
            Some(l) => Ok(l),
            None => Err(CloudError::invalid(
                &path,
                Format::Ptx,
                format!("line {next}: the file ends where {what} was expected (truncated)"),
            )),
        }
    }

    /// Skips empty lines; returns the first non-empty one, or `None` at the end of the file.
    /// Returns the line's number too.
    fn first_nonblank(&mut self) -> Result<Option<(u64, Vec<u8>)>, CloudError> {
        loop {
            let n = self.reader.line_no + 1;
            match self.line()? {
                None => return Ok(None),
                Some(l) if l.iter().all(|b| b.is_ascii_whitespace()) => continue,
                Some(l) => return Ok(Some((n, l.to_vec()))),
            }
        }
    }

    fn parse_count(&self, n: u64, line: &[u8], what: &str) -> Result<u64, CloudError> {
        std::str::from_utf8(line)
            .ok()
            // A byte-order mark may precede the first line (Windows tools).
            .map(|s| s.trim().trim_start_matches('\u{feff}'))
            .and_then(|s| s.parse::<u64>().ok())
            .ok_or_else(|| {
                self.bad(
                    n,
                    format!(
                        "expected the number of {what} (a whole number), found {:?}",
                        excerpt(line)
                    ),
                )
            })
    }

    fn parse_numbers<const N: usize>(&mut self, what: &str) -> Result<[f64; N], CloudError> {
        let n = self.reader.line_no + 1;
        let line = self.required_line(what)?.to_vec();
        let text = std::str::from_utf8(&line)
            .map_err(|_| self.bad(n, format!("{what}: the line is not text")))?;
        let mut out = [0.0; N];
        let mut fields = text.split_ascii_whitespace();
        for (i, slot) in out.iter_mut().enumerate() {
            let f = fields.next().ok_or_else(|| {
                self.bad(
                    n,
                    format!(
                        "{what}: expected {N} numbers, found {i}: {:?}",
                        excerpt(&line)
                    ),
                )
            })?;
            let v: f64 = f.parse().map_err(|_| {
                self.bad(
                    n,
                    format!("{what}: {:?} is not a number", excerpt(f.as_bytes())),
                )
            })?;
            if !v.is_finite() {
                return Err(self.bad(n, format!("{what}: {f} is not a finite number")));
            }
            *slot = v;
        }
        if fields.next().is_some() {
            return Err(self.bad(
                n,
                format!(
                    "{what}: expected {N} numbers, found more: {:?}",
                    excerpt(&line)
                ),
            ));
        }
        Ok(out)
    }

    /// Parses a scan header whose first (columns) line has already been read. `scan` is the
    /// scan's index, for messages.
    fn header(&mut self, scan: usize, first: (u64, Vec<u8>)) -> Result<ScanHeader, CloudError> {
        let cols = self.parse_count(first.0, &first.1, "columns")?;
        let n = self.reader.line_no + 1;
        let rows_line = self.required_line("the number of rows")?.to_vec();
        let rows = self.parse_count(n, &rows_line, "rows")?;
        let position = self.parse_numbers::<3>("scanner position")?;
        for axis in ["scanner X axis", "scanner Y axis", "scanner Z axis"] {
            self.parse_numbers::<3>(axis)?;
        }
        let matrix_line = self.reader.line_no + 1;
        let mut matrix = [[0.0; 4]; 4];
        for (i, row) in matrix.iter_mut().enumerate() {
            *row = self.parse_numbers::<4>(&format!("transformation matrix row {}", i + 1))?;
        }
        let bad = |reason: String| {
            CloudError::invalid(
                &self.path,
                Format::Ptx,
                format!("scan {scan} (matrix at line {matrix_line}): {reason}"),
            )
        };
        // Row-vector convention: the last column must be (0, 0, 0, 1) for an affine transform.
        let last_col = [matrix[0][3], matrix[1][3], matrix[2][3], matrix[3][3]];
        if last_col
            .iter()
            .zip([0.0, 0.0, 0.0, 1.0])
            .any(|(a, b)| (a - b).abs() > 1e-9)
        {
            return Err(bad(format!(
                "the last column is {last_col:?}, not (0, 0, 0, 1): not an affine transform"
            )));
        }
        let m = &matrix;
        let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
        if !det.is_finite() || det.abs() < 1e-12 {
            return Err(bad(format!(
                "the 3×3 part is singular (determinant {det}): it would collapse the scan"
            )));
        }
        let cells = cols
            .checked_mul(rows)
            .ok_or_else(|| self.bad(first.0, format!("{cols} columns × {rows} rows overflows")))?;
        let remaining = self.file_len.saturating_sub(self.reader.offset());
        // The last line may lack its newline.
        let need = u128::from(cells) * u128::from(MIN_POINT_LINE_BYTES);
        if cells > 0 && need - 1 > u128::from(remaining) {
            return Err(self.bad(
                first.0,
                format!(
                    "scan {scan} declares {cols} × {rows} = {cells} points, which need at least {need} bytes, but only {remaining} bytes remain"
                ),
            ));
        }
        let t = [matrix[3][0], matrix[3][1], matrix[3][2]];
        let matches = (0..3).all(|i| (position[i] - t[i]).abs() <= ORIGIN_MATCH_M);
        let origin = if matches {
            t
        } else {
            transform(&matrix, position)
        };
        // Finite numbers can still overflow in the transform (1e300 · 1e300).
        if !origin.iter().all(|v| v.is_finite()) {
            return Err(bad(format!(
                "the scanner position {position:?} transformed by the matrix is not finite ({origin:?})"
            )));
        }
        Ok(ScanHeader {
            cols,
            rows,
            cells,
            matrix,
            origin,
        })
    }

    /// Skips `cells` point lines (structure pass), checking only that they exist.
    fn skip_points(&mut self, scan: usize, cells: u64) -> Result<(), CloudError> {
        for i in 0..cells {
            let n = self.reader.line_no + 1;
            if self.line()?.is_none() {
                return Err(self.bad(
                    n,
                    format!("scan {scan} declares {cells} points, but the file ends after {i} (truncated)"),
                ));
            }
        }
        Ok(())
    }
}

/// Streaming PTX reader: see the module docs.
pub struct PtxSource {
    info: SourceInfo,
    parser: Parser,
    headers: Vec<ScanHeader>,
    /// Index of the next header to parse.
    next_scan: usize,
    /// Scan whose points are being read.
    current: usize,
    /// Point lines left in the current scan.
    remaining: u64,
    /// Zero-based index of the next point line in the file (for messages).
    cell: u64,
    /// The point lines read so far.
    shape: LineShape,
}

impl std::fmt::Debug for PtxSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PtxSource")
            .field("info", &self.info)
            .field("current", &self.current)
            .field("remaining", &self.remaining)
            .finish()
    }
}

impl PtxSource {
    /// Opens the file, reads it once to find and validate every scan header (see the module
    /// docs), and positions the reader at the first point.
    pub fn open(path: &Path) -> Result<Self, CloudError> {
        let mut pre = Parser::open(path)?;
        let mut headers = Vec::new();
        while let Some(first) = pre.first_nonblank()? {
            if headers.len() == MAX_SCANS {
                return Err(pre.bad(first.0, format!("more than {MAX_SCANS} scans in one file")));
            }
            let h = pre.header(headers.len(), first)?;
            pre.skip_points(headers.len(), h.cells)?;
            headers.push(h);
        }
        if headers.is_empty() {
            return Err(CloudError::invalid(
                path,
                Format::Ptx,
                "the file holds no scan (it is empty or blank)",
            ));
        }
        let total: u128 = headers.iter().map(|h| u128::from(h.cells)).sum();
        let info = SourceInfo {
            path: path.to_path_buf(),
            format: Format::Ptx,
            // Every scan fits in the file (checked), so the sum does too.
            declared_points: Some(u64::try_from(total).unwrap_or(u64::MAX)),
            scans: headers
                .iter()
                .map(|h| ScanInfo {
                    points: Some(h.cells),
                    origin: Some(h.origin),
                })
                .collect(),
            acquired_at: None,
        };
        Ok(Self {
            info,
            parser: Parser::open(path)?,
            headers,
            next_scan: 0,
            current: 0,
            remaining: 0,
            cell: 0,
            shape: LineShape::default(),
        })
    }
}

impl PointSource for PtxSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn next_chunk(
        &mut self,
        chunk: &mut PointChunk,
        max_points: usize,
    ) -> Result<bool, CloudError> {
        chunk.xyz.clear();
        let max = max_points.max(1);
        loop {
            while self.remaining == 0 {
                if self.next_scan == self.headers.len() {
                    return Ok(false);
                }
                let k = self.next_scan;
                let Some(first) = self.parser.first_nonblank()? else {
                    return Err(CloudError::invalid(
                        &self.info.path,
                        Format::Ptx,
                        format!("scan {k} disappeared: the file changed while it was read"),
                    ));
                };
                let h = self.parser.header(k, first)?;
                let expected = &self.headers[k];
                if (h.cols, h.rows) != (expected.cols, expected.rows) {
                    return Err(CloudError::invalid(
                        &self.info.path,
                        Format::Ptx,
                        format!("scan {k} changed its size: the file changed while it was read"),
                    ));
                }
                self.current = k;
                self.next_scan += 1;
                self.remaining = h.cells;
            }
            let m = self.headers[self.current].matrix;
            // Field borrows (not methods) so the line can stay in the reader's buffer.
            let Parser { path, reader, .. } = &mut self.parser;
            while self.remaining > 0 && chunk.xyz.len() < max {
                let n = reader.line_no + 1;
                let index = self.cell;
                let line = match reader.next_line_end() {
                    Ok(Some(l)) => l,
                    Ok(None) => {
                        return Err(CloudError::invalid(
                            path,
                            Format::Ptx,
                            format!(
                                "line {n}: the file ends inside scan {} (it changed while it was read)",
                                self.current
                            ),
                        ));
                    }
                    Err(e) => return Err(line_error(path, n, e)),
                };
                let local = parse_point(path, n, line, index, &mut self.shape)?;
                self.remaining -= 1;
                self.cell += 1;
                if local == [0.0; 3] {
                    continue;
                }
                let p = transform(&m, local);
                check_finite(path, index, p)?;
                chunk.xyz.push(p);
            }
            if !chunk.xyz.is_empty() {
                chunk.scan = self.current;
                return Ok(true);
            }
        }
    }
}

/// Writes `scans` to a new PTX file at `path`, one PTX scan per [`WriterScan`], each as a grid
/// of `n` columns × 1 row. Points are the scanner-local coordinates (the pose maps them to the
/// world, as for E57); the pose becomes the header's scanner position and axes and the 4×4
/// matrix (identity when `None`). `acquired_at` is ignored: PTX has no field for it.
///
/// Coordinates are written with 6 decimals (1 µm), intensity as 0.5 (unknown). A local point
/// that would print as `0 0 0` is an error, since PTX reserves that for missing points. When a
/// scan's iterator does not report its exact length, the column count is written as a padded
/// placeholder and filled in after the points. The file is written as `path` + `.part` and
/// renamed when complete. Returns the number of points written.
///
/// ```no_run
/// use damwatch::cloud::{e57::WriterScan, ptx};
/// let world = (0..1000).map(|i| [20.0, i as f64 * 0.01, 3.0]);
/// ptx::write(std::path::Path::new("epoch.ptx"), [WriterScan::from_world(world, [0.0; 3])])?;
/// # Ok::<(), damwatch::cloud::CloudError>(())
/// ```
pub fn write<S, P>(path: &Path, scans: S) -> Result<u64, CloudError>
where
    S: IntoIterator<Item = WriterScan<P>>,
    P: IntoIterator<Item = [f64; 3]>,
{
    let part = part_path(path);
    match write_part(path, &part, scans) {
        Ok(n) => {
            std::fs::rename(&part, path).map_err(|e| CloudError::io(path, e))?;
            Ok(n)
        }
        Err(e) => {
            // Best effort: the error that matters is the one being returned.
            let _ = std::fs::remove_file(&part);
            Err(e)
        }
    }
}

/// Width of the placeholder column count: any u64 fits in 20 digits.
const COUNT_WIDTH: usize = 20;

fn write_part<S, P>(path: &Path, part: &Path, scans: S) -> Result<u64, CloudError>
where
    S: IntoIterator<Item = WriterScan<P>>,
    P: IntoIterator<Item = [f64; 3]>,
{
    let io = |e: std::io::Error| CloudError::io(path, e);
    let file = File::create(part).map_err(io)?;
    let mut w = BufWriter::with_capacity(BUFFER_BYTES, file);
    let mut total = 0u64;
    for (k, scan) in scans.into_iter().enumerate() {
        let pose = scan.pose.unwrap_or_else(super::e57::Pose::identity);
        let r = pose.rotation_matrix().ok_or_else(|| {
            CloudError::invalid(
                path,
                Format::Ptx,
                format!(
                    "writing scan {k}: the pose is not finite or its quaternion is zero: {pose:?}"
                ),
            )
        })?;
        let t = pose.translation_m;
        let points = scan.points.into_iter();
        let exact = match points.size_hint() {
            (lo, Some(hi)) if lo == hi => Some(lo as u64),
            _ => None,
        };
        let count_pos = w.stream_position().map_err(io)?;
        match exact {
            Some(n) => writeln!(w, "{n}"),
            None => writeln!(w, "{:<COUNT_WIDTH$}", 0),
        }
        .map_err(io)?;
        writeln!(w, "1").map_err(io)?;
        writeln!(w, "{:.6} {:.6} {:.6}", t[0], t[1], t[2]).map_err(io)?;
        // Row i of the PTX matrix is the image of local axis i: column i of R.
        for i in 0..3 {
            writeln!(w, "{:.9} {:.9} {:.9}", r[0][i], r[1][i], r[2][i]).map_err(io)?;
        }
        for i in 0..3 {
            writeln!(w, "{:.9} {:.9} {:.9} 0", r[0][i], r[1][i], r[2][i]).map_err(io)?;
        }
        writeln!(w, "{:.6} {:.6} {:.6} 1", t[0], t[1], t[2]).map_err(io)?;
        let mut n = 0u64;
        for p in points {
            check_finite(path, total + n, p)?;
            // Values under half a micrometre print as 0.000000.
            if p.iter().all(|v| v.abs() < 5e-7) {
                return Err(CloudError::invalid(
                    path,
                    Format::Ptx,
                    format!(
                        "writing scan {k}: point {n} is at the scanner origin {p:?}, which PTX reserves for missing points"
                    ),
                ));
            }
            writeln!(w, "{:.6} {:.6} {:.6} 0.500000", p[0], p[1], p[2]).map_err(io)?;
            n += 1;
        }
        match exact {
            Some(e) if e != n => {
                return Err(CloudError::invalid(
                    path,
                    Format::Ptx,
                    format!("writing scan {k}: the points announced {e} items but yielded {n}"),
                ));
            }
            Some(_) => {}
            None => {
                let end = w.stream_position().map_err(io)?;
                w.seek(SeekFrom::Start(count_pos)).map_err(io)?;
                write!(w, "{n:<COUNT_WIDTH$}").map_err(io)?;
                w.seek(SeekFrom::Start(end)).map_err(io)?;
            }
        }
        total += n;
    }
    let file = w.into_inner().map_err(|e| io(e.into_error()))?;
    file.sync_all().map_err(io)?;
    Ok(total)
}
