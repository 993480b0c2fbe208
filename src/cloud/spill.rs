//! Sources that can be read more than once, and in-memory sources.
//!
//! The cluster algorithm reads an epoch in several passes (frame, extent, count, fill). A
//! [`Replay`] opens a fresh [`PointSource`] for each pass. Uncompressed LAS is cheap to read
//! again, so it re-opens the file; formats that are expensive to decode (LAZ, E57, text) are
//! decoded once into a temporary spill file of raw f64 triplets that later passes read back.

use std::path::{Path, PathBuf};

use super::{CloudError, Format, PointChunk, PointSource, ReadOptions, ScanInfo, SourceInfo};

/// Something that can open the same points again, once per pass.
pub trait Replay: Sync {
    /// Opens a new reader positioned at the first point.
    fn open(&self) -> Result<Box<dyn PointSource>, CloudError>;

    /// Opens the points as at most `max_parts` consecutive ranges that can be read at the same
    /// time, each by its own reader. Read one after the other, in order, they yield exactly the
    /// points of [`Replay::open`], in the same order. The split depends only on the data and
    /// `max_parts` (never on the machine), so two passes get the same parts. The default is one
    /// part: a source that cannot be entered in the middle.
    fn open_parts(&self, max_parts: usize) -> Result<Vec<Box<dyn PointSource>>, CloudError> {
        let _ = max_parts;
        Ok(vec![self.open()?])
    }
}

/// Points below which a part is not worth its own reader (a quarter of a million points: about
/// 5 ms of work, where starting a reader costs microseconds).
pub const PART_POINTS: u64 = 1 << 18;

/// How many parts of about equal size `total` points make: at least one, at most `max_parts`,
/// none smaller than [`PART_POINTS`] unless there is only one.
pub fn part_count(total: u64, max_parts: usize) -> usize {
    let by_size = total.div_ceil(PART_POINTS).max(1);
    by_size.min(max_parts.max(1) as u64) as usize
}

/// The range `(first, count)` of part `k` of `parts` over `total` points.
pub fn part_range(total: u64, parts: usize, k: usize) -> (u64, u64) {
    let p = parts.max(1) as u64;
    let k = k as u64;
    let first = total * k / p;
    let next = total * (k + 1) / p;
    (first, next - first)
}

/// One scan's points and its optional scanner origin.
pub type ScanPoints = (Vec<[f64; 3]>, Option<[f64; 3]>);

/// Points held in memory (tests, and callers that already have them).
#[derive(Debug, Clone)]
pub struct MemoryCloud {
    info: SourceInfo,
    /// Points per scan, in scan order (shared: every pass reads the same memory).
    scans: std::sync::Arc<Vec<Vec<[f64; 3]>>>,
}

impl MemoryCloud {
    /// One scan of points, with an optional scanner origin.
    pub fn new(points: Vec<[f64; 3]>, origin: Option<[f64; 3]>) -> Self {
        Self::with_scans(vec![(points, origin)])
    }

    /// Several scans, each with its optional scanner origin.
    pub fn with_scans(scans: Vec<ScanPoints>) -> Self {
        let info = SourceInfo {
            path: PathBuf::from("<memory>"),
            format: Format::Las,
            declared_points: Some(scans.iter().map(|s| s.0.len() as u64).sum()),
            scans: scans
                .iter()
                .map(|(p, o)| ScanInfo {
                    points: Some(p.len() as u64),
                    origin: *o,
                })
                .collect(),
            acquired_at: None,
        };
        Self {
            info,
            scans: std::sync::Arc::new(scans.into_iter().map(|s| s.0).collect()),
        }
    }

    /// All points, scans concatenated.
    pub fn points(&self) -> impl Iterator<Item = &[f64; 3]> {
        self.scans.iter().flatten()
    }
}

impl Replay for MemoryCloud {
    fn open(&self) -> Result<Box<dyn PointSource>, CloudError> {
        Ok(Box::new(MemorySource {
            cloud: self.clone(),
            scan: 0,
            pos: 0,
            left: usize::MAX,
        }))
    }

    fn open_parts(&self, max_parts: usize) -> Result<Vec<Box<dyn PointSource>>, CloudError> {
        let total: usize = self.scans.iter().map(Vec::len).sum();
        let parts = part_count(total as u64, max_parts);
        Ok((0..parts)
            .map(|k| {
                let (first, count) = part_range(total as u64, parts, k);
                // The scan and position of global point `first`.
                let (mut scan, mut pos) = (0, first as usize);
                while scan < self.scans.len() && pos >= self.scans[scan].len() {
                    pos -= self.scans[scan].len();
                    scan += 1;
                }
                Box::new(MemorySource {
                    cloud: self.clone(),
                    scan,
                    pos,
                    left: count as usize,
                }) as Box<dyn PointSource>
            })
            .collect())
    }
}

struct MemorySource {
    cloud: MemoryCloud,
    scan: usize,
    pos: usize,
    /// Points this reader may still hand out (its part's end).
    left: usize,
}

impl PointSource for MemorySource {
    fn info(&self) -> &SourceInfo {
        &self.cloud.info
    }

    fn next_chunk(
        &mut self,
        chunk: &mut PointChunk,
        max_points: usize,
    ) -> Result<bool, CloudError> {
        chunk.xyz.clear();
        while self.scan < self.cloud.scans.len() && self.left > 0 {
            let pts = &self.cloud.scans[self.scan];
            if self.pos < pts.len() {
                let n = max_points.max(1).min(self.left);
                let end = (self.pos + n).min(pts.len());
                chunk.xyz.extend_from_slice(&pts[self.pos..end]);
                chunk.scan = self.scan;
                self.left -= end - self.pos;
                self.pos = end;
                return Ok(true);
            }
            self.scan += 1;
            self.pos = 0;
        }
        Ok(false)
    }

    fn skip_points(&mut self, n: u64) -> Result<u64, CloudError> {
        let mut left = n.min(self.left as u64) as usize;
        let mut done = 0u64;
        while left > 0 && self.scan < self.cloud.scans.len() {
            let len = self.cloud.scans[self.scan].len();
            let k = (len - self.pos.min(len)).min(left);
            self.pos += k;
            self.left -= k;
            left -= k;
            done += k as u64;
            if self.pos >= len {
                self.scan += 1;
                self.pos = 0;
            }
        }
        Ok(done)
    }
}

/// A file on disk, re-opened for every pass.
#[derive(Debug, Clone)]
pub struct FileCloud {
    path: PathBuf,
    options: ReadOptions,
}

impl FileCloud {
    /// A file to be read with `options`.
    pub fn new(path: &Path, options: ReadOptions) -> Self {
        Self {
            path: path.to_path_buf(),
            options,
        }
    }
}

impl Replay for FileCloud {
    fn open(&self) -> Result<Box<dyn PointSource>, CloudError> {
        super::open(&self.path, &self.options)
    }

    /// Uncompressed LAS splits into record ranges; any other file is one part.
    fn open_parts(&self, max_parts: usize) -> Result<Vec<Box<dyn PointSource>>, CloudError> {
        if !matches!(super::detect(&self.path), Ok(Format::Las)) {
            return Ok(vec![self.open()?]);
        }
        let Some(mut first) = super::las::LasSource::open_range(&self.path, 0, u64::MAX)? else {
            return Ok(vec![self.open()?]); // LAZ behind a .las name
        };
        let total = first.info().declared_points.unwrap_or(0);
        let parts = part_count(total, max_parts);
        // The reader that told the count becomes the first part.
        first.keep_first(part_range(total, parts, 0).1);
        let mut out: Vec<Box<dyn PointSource>> = Vec::with_capacity(parts);
        out.push(Box::new(first));
        for k in 1..parts {
            let (at, count) = part_range(total, parts, k);
            let part =
                super::las::LasSource::open_range(&self.path, at, count)?.ok_or_else(|| {
                    CloudError::invalid(
                        &self.path,
                        Format::Las,
                        "the file changed from uncompressed to compressed while it was read",
                    )
                })?;
            if part.info().declared_points != Some(total) {
                return Err(CloudError::invalid(
                    &self.path,
                    Format::Las,
                    "the file changed while it was opened (a different point count)",
                ));
            }
            out.push(Box::new(part));
        }
        Ok(out)
    }
}

/// A file whose format is expensive to decode (LAZ, E57, text), read in several passes: the
/// first pass decodes it and writes the points to a temporary spill file (raw little-endian f64
/// triplets, chunk by chunk); later passes read the spill, split the same way every time. The
/// spill is deleted when this value is dropped. If the spilling pass does not finish, the next
/// pass decodes the file again.
///
/// [`SpillCloud::read_once`] is for a file that is usually read once, by a pass that keeps
/// little of it (the reference's changed fields for C2C): its first pass reads the file itself,
/// in one part, and writes nothing, and only a second pass spills. It is not the default because
/// a first pass that keeps every point (the fit's placement) would then allocate its blocks
/// while the parallel LAZ decoder allocates and frees its chunk buffers on the same threads: the
/// allocator's per-thread heaps fragment, and the peak memory of a 20 M point LAZ pair rose from
/// 270 MB to 340–460 MB when that was tried. Decoding first, while nothing else is allocated,
/// does not fragment.
#[derive(Debug)]
pub struct SpillCloud {
    path: PathBuf,
    options: ReadOptions,
    dir: Option<PathBuf>,
    state: std::sync::Arc<std::sync::Mutex<Option<Spilled>>>,
    /// The first pass reads the file itself ([`SpillCloud::read_once`]).
    direct_first: bool,
    /// Set once the first pass has been handed the file itself.
    first_pass_taken: std::sync::atomic::AtomicBool,
}

#[derive(Debug)]
struct Spilled {
    file: std::sync::Arc<tempfile::NamedTempFile>,
    info: SourceInfo,
    /// Byte offset and point count of every chunk in the spill, in order.
    index: std::sync::Arc<Vec<(u64, u32)>>,
}

impl SpillCloud {
    /// A file to be read with `options`; spills go to `dir` (default: the system temp folder).
    pub fn new(path: &Path, options: ReadOptions, dir: Option<&Path>) -> Self {
        Self {
            path: path.to_path_buf(),
            options,
            dir: dir.map(Path::to_path_buf),
            state: Default::default(),
            direct_first: false,
            first_pass_taken: Default::default(),
        }
    }

    /// A file that is usually read once: the first pass reads the file itself and writes no
    /// spill; a second pass spills, and every later one reads the spill.
    pub fn read_once(path: &Path, options: ReadOptions, dir: Option<&Path>) -> Self {
        Self {
            direct_first: true,
            ..Self::new(path, options, dir)
        }
    }
}

/// Opens `path` for several passes: uncompressed LAS and binary formats are re-read, the rest
/// is decoded once and spilled.
pub fn replay_file(path: &Path, options: &ReadOptions) -> Result<Box<dyn Replay>, CloudError> {
    Ok(match super::detect(path)? {
        Format::Las => Box::new(FileCloud::new(path, options.clone())),
        _ => Box::new(SpillCloud::new(path, options.clone(), None)),
    })
}

/// Like [`replay_file`], but infallible: a file whose format cannot be detected is returned as a
/// plain [`FileCloud`], whose first `open` then reports why. `Send`, so that one thread can read
/// the metadata and another fit the points.
pub fn replay_for(path: &Path, options: &ReadOptions) -> Box<dyn Replay + Send> {
    replay_as(path, options, SpillCloud::new)
}

/// Like [`replay_for`], for a file that is usually read once by a pass that keeps little of
/// it: a LAZ, E57 or text file is spilled only if a second pass comes
/// ([`SpillCloud::read_once`]).
pub fn replay_once_for(path: &Path, options: &ReadOptions) -> Box<dyn Replay> {
    replay_as(path, options, SpillCloud::read_once)
}

fn replay_as(
    path: &Path,
    options: &ReadOptions,
    spill: fn(&Path, ReadOptions, Option<&Path>) -> SpillCloud,
) -> Box<dyn Replay + Send> {
    match super::detect(path) {
        Ok(Format::Las) | Err(_) => Box::new(FileCloud::new(path, options.clone())),
        Ok(_) => Box::new(spill(path, options.clone(), None)),
    }
}

impl Replay for SpillCloud {
    fn open(&self) -> Result<Box<dyn PointSource>, CloudError> {
        let guard = self.state.lock().map_err(|_| {
            CloudError::io(&self.path, std::io::Error::other("spill state poisoned"))
        })?;
        if let Some(s) = guard.as_ref() {
            return self.read_spill(s, 0, usize::MAX);
        }
        drop(guard);
        let inner = super::open(&self.path, &self.options)?;
        let tmp = match &self.dir {
            Some(d) => tempfile::Builder::new()
                .prefix(".damwatch-spill-")
                .tempfile_in(d),
            None => tempfile::Builder::new()
                .prefix("damwatch-spill-")
                .tempfile(),
        }
        .map_err(|e| CloudError::spill(&self.path, e))?;
        let writer = tmp.reopen().map_err(|e| CloudError::spill(&self.path, e))?;
        Ok(Box::new(SpillWriter {
            inner,
            writer: Some(std::io::BufWriter::with_capacity(1 << 20, writer)),
            tmp: Some(tmp),
            state: self.state.clone(),
            path: self.path.clone(),
            bytes: Vec::new(),
            index: Vec::new(),
            written: 0,
        }))
    }

    /// Parts of whole spilled chunks, of about equal point counts (for [`SpillCloud::read_once`],
    /// the first pass is the file itself, in one part).
    fn open_parts(&self, max_parts: usize) -> Result<Vec<Box<dyn PointSource>>, CloudError> {
        use std::sync::atomic::Ordering;
        let guard = self.state.lock().map_err(|_| {
            CloudError::io(&self.path, std::io::Error::other("spill state poisoned"))
        })?;
        if self.direct_first
            && guard.is_none()
            && !self.first_pass_taken.swap(true, Ordering::SeqCst)
        {
            return Ok(vec![super::open(&self.path, &self.options)?]);
        }
        let Some(s) = guard.as_ref() else {
            // Decode and spill the whole file first, so that this pass and every later one
            // split the same spill the same way.
            drop(guard);
            let mut writer = self.open()?;
            let mut chunk = PointChunk::with_capacity(super::DEFAULT_CHUNK_POINTS);
            while writer.next_chunk(&mut chunk, super::DEFAULT_CHUNK_POINTS)? {
                crate::progress::tick();
            }
            drop(writer);
            let spilled = self.state.lock().map_err(|_| {
                CloudError::io(&self.path, std::io::Error::other("spill state poisoned"))
            })?;
            if spilled.is_none() {
                return Err(CloudError::io(
                    &self.path,
                    std::io::Error::other("the spill file was not published"),
                ));
            }
            drop(spilled);
            return self.open_parts(max_parts);
        };
        let total: u64 = s.index.iter().map(|&(_, n)| u64::from(n)).sum();
        let parts = part_count(total, max_parts);
        let mut out = Vec::with_capacity(parts);
        let (mut chunk, mut seen) = (0usize, 0u64);
        for k in 0..parts {
            let (first, count) = part_range(total, parts, k);
            let end = first + count;
            // Whole chunks: a part takes every chunk that starts before its end.
            let start = chunk;
            while chunk < s.index.len() && seen < end {
                seen += u64::from(s.index[chunk].1);
                chunk += 1;
            }
            if chunk > start {
                out.push(self.read_spill(s, start, chunk - start)?);
            }
        }
        if out.is_empty() {
            out.push(self.read_spill(s, 0, 0)?);
        }
        Ok(out)
    }
}

impl SpillCloud {
    /// A reader of `chunks` spilled chunks from chunk `from`.
    fn read_spill(
        &self,
        s: &Spilled,
        from: usize,
        chunks: usize,
    ) -> Result<Box<dyn PointSource>, CloudError> {
        use std::io::Seek;
        let mut f =
            std::fs::File::open(s.file.path()).map_err(|e| CloudError::spill(&self.path, e))?;
        if let Some(&(at, _)) = s.index.get(from) {
            f.seek(std::io::SeekFrom::Start(at))
                .map_err(|e| CloudError::spill(&self.path, e))?;
        }
        Ok(Box::new(SpillReader {
            // Small: every part of a pass holds one from the start, and chunk reads bypass it.
            reader: std::io::BufReader::with_capacity(64 << 10, f),
            info: s.info.clone(),
            path: self.path.clone(),
            buf: Vec::new(),
            chunks_left: chunks,
            _keep: s.file.clone(),
        }))
    }
}

struct SpillWriter {
    inner: Box<dyn PointSource>,
    writer: Option<std::io::BufWriter<std::fs::File>>,
    tmp: Option<tempfile::NamedTempFile>,
    /// Where the finished spill is published for later passes.
    state: std::sync::Arc<std::sync::Mutex<Option<Spilled>>>,
    path: PathBuf,
    bytes: Vec<u8>,
    /// Offset and size of every chunk written so far.
    index: Vec<(u64, u32)>,
    written: u64,
}

impl PointSource for SpillWriter {
    fn info(&self) -> &SourceInfo {
        self.inner.info()
    }

    fn next_chunk(
        &mut self,
        chunk: &mut PointChunk,
        max_points: usize,
    ) -> Result<bool, CloudError> {
        let more = self.inner.next_chunk(chunk, max_points)?;
        let path = &self.path;
        if more {
            if let Some(w) = self.writer.as_mut() {
                use std::io::Write;
                self.bytes.clear();
                self.bytes
                    .extend_from_slice(&(chunk.scan as u32).to_le_bytes());
                self.bytes
                    .extend_from_slice(&(chunk.xyz.len() as u32).to_le_bytes());
                for p in &chunk.xyz {
                    for c in p {
                        self.bytes.extend_from_slice(&c.to_le_bytes());
                    }
                }
                w.write_all(&self.bytes)
                    .map_err(|e| CloudError::spill(path, e))?;
                self.index.push((self.written, chunk.xyz.len() as u32));
                self.written += self.bytes.len() as u64;
            }
        } else if let (Some(mut w), Some(tmp)) = (self.writer.take(), self.tmp.take()) {
            use std::io::Write;
            w.flush().map_err(|e| CloudError::spill(path, e))?;
            let mut guard = self
                .state
                .lock()
                .map_err(|_| CloudError::io(path, std::io::Error::other("spill state poisoned")))?;
            *guard = Some(Spilled {
                file: std::sync::Arc::new(tmp),
                info: self.inner.info().clone(),
                index: std::sync::Arc::new(std::mem::take(&mut self.index)),
            });
        }
        Ok(more)
    }
}

/// Points in a spilled chunk, at most: far more than any reader hands out at a time
/// ([`super::DEFAULT_CHUNK_POINTS`], or a pass's chunk size).
const MAX_SPILLED_CHUNK_POINTS: usize = 1 << 22;

struct SpillReader {
    reader: std::io::BufReader<std::fs::File>,
    info: SourceInfo,
    path: PathBuf,
    buf: Vec<u8>,
    /// Spilled chunks this reader may still read (its part's end).
    chunks_left: usize,
    _keep: std::sync::Arc<tempfile::NamedTempFile>,
}

impl PointSource for SpillReader {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn next_chunk(
        &mut self,
        chunk: &mut PointChunk,
        _max_points: usize,
    ) -> Result<bool, CloudError> {
        use std::io::Read;
        chunk.xyz.clear();
        if self.chunks_left == 0 {
            return Ok(false);
        }
        self.chunks_left -= 1;
        let mut head = [0u8; 8];
        match self.reader.read_exact(&mut head) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(false),
            Err(e) => return Err(CloudError::spill(&self.path, e)),
        }
        let scan = u32::from_le_bytes([head[0], head[1], head[2], head[3]]) as usize;
        let n = u32::from_le_bytes([head[4], head[5], head[6], head[7]]) as usize;
        // The spill was written by this process from chunks of at most the reader's chunk size;
        // a header beyond any chunk it writes means a damaged temporary file (a failing disk),
        // which must give an error, not an allocation of up to 100 GB.
        if n > MAX_SPILLED_CHUNK_POINTS {
            return Err(CloudError::spill(
                &self.path,
                std::io::Error::other(format!(
                    "the temporary copy is damaged: a chunk header claims {n} points"
                )),
            ));
        }
        self.buf.resize(n * 24, 0);
        self.reader
            .read_exact(&mut self.buf)
            .map_err(|e| CloudError::spill(&self.path, e))?;
        chunk.scan = scan;
        chunk.xyz.reserve(n);
        for p in self.buf.chunks_exact(24) {
            let f = |i: usize| {
                let mut b = [0u8; 8];
                b.copy_from_slice(&p[i..i + 8]);
                f64::from_le_bytes(b)
            };
            chunk.xyz.push([f(0), f(8), f(16)]);
        }
        Ok(true)
    }
}
