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
        }))
    }
}

struct MemorySource {
    cloud: MemoryCloud,
    scan: usize,
    pos: usize,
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
        while self.scan < self.cloud.scans.len() {
            let pts = &self.cloud.scans[self.scan];
            if self.pos < pts.len() {
                let end = (self.pos + max_points.max(1)).min(pts.len());
                chunk.xyz.extend_from_slice(&pts[self.pos..end]);
                chunk.scan = self.scan;
                self.pos = end;
                return Ok(true);
            }
            self.scan += 1;
            self.pos = 0;
        }
        Ok(false)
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
}

/// A file whose format is expensive to decode (LAZ, E57, text): the first pass decodes it and
/// writes the points to a temporary spill file (raw little-endian f64 triplets, chunk by chunk);
/// later passes read the spill. The spill is deleted when this value is dropped. If the first
/// pass does not finish, the next pass decodes the file again.
#[derive(Debug)]
pub struct SpillCloud {
    path: PathBuf,
    options: ReadOptions,
    dir: Option<PathBuf>,
    state: std::sync::Arc<std::sync::Mutex<Option<Spilled>>>,
}

#[derive(Debug)]
struct Spilled {
    file: std::sync::Arc<tempfile::NamedTempFile>,
    info: SourceInfo,
}

impl SpillCloud {
    /// A file to be read with `options`; spills go to `dir` (default: the system temp folder).
    pub fn new(path: &Path, options: ReadOptions, dir: Option<&Path>) -> Self {
        Self {
            path: path.to_path_buf(),
            options,
            dir: dir.map(Path::to_path_buf),
            state: Default::default(),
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
/// plain [`FileCloud`], whose first `open` then reports why.
pub fn replay_for(path: &Path, options: &ReadOptions) -> Box<dyn Replay> {
    match super::detect(path) {
        Ok(Format::Las) | Err(_) => Box::new(FileCloud::new(path, options.clone())),
        Ok(_) => Box::new(SpillCloud::new(path, options.clone(), None)),
    }
}

impl Replay for SpillCloud {
    fn open(&self) -> Result<Box<dyn PointSource>, CloudError> {
        let guard = self.state.lock().map_err(|_| {
            CloudError::io(&self.path, std::io::Error::other("spill state poisoned"))
        })?;
        if let Some(s) = guard.as_ref() {
            let f =
                std::fs::File::open(s.file.path()).map_err(|e| CloudError::io(&self.path, e))?;
            return Ok(Box::new(SpillReader {
                reader: std::io::BufReader::with_capacity(1 << 20, f),
                info: s.info.clone(),
                path: self.path.clone(),
                buf: Vec::new(),
                _keep: s.file.clone(),
            }));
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
        .map_err(|e| CloudError::io(&self.path, e))?;
        let writer = tmp.reopen().map_err(|e| CloudError::io(&self.path, e))?;
        Ok(Box::new(SpillWriter {
            inner,
            writer: Some(std::io::BufWriter::with_capacity(1 << 20, writer)),
            tmp: Some(tmp),
            state: self.state.clone(),
            path: self.path.clone(),
            bytes: Vec::new(),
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
                    .map_err(|e| CloudError::io(path, e))?;
            }
        } else if let (Some(mut w), Some(tmp)) = (self.writer.take(), self.tmp.take()) {
            use std::io::Write;
            w.flush().map_err(|e| CloudError::io(path, e))?;
            let mut guard = self
                .state
                .lock()
                .map_err(|_| CloudError::io(path, std::io::Error::other("spill state poisoned")))?;
            *guard = Some(Spilled {
                file: std::sync::Arc::new(tmp),
                info: self.inner.info().clone(),
            });
        }
        Ok(more)
    }
}

struct SpillReader {
    reader: std::io::BufReader<std::fs::File>,
    info: SourceInfo,
    path: PathBuf,
    buf: Vec<u8>,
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
        let mut head = [0u8; 8];
        match self.reader.read_exact(&mut head) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(false),
            Err(e) => return Err(CloudError::io(&self.path, e)),
        }
        let scan = u32::from_le_bytes([head[0], head[1], head[2], head[3]]) as usize;
        let n = u32::from_le_bytes([head[4], head[5], head[6], head[7]]) as usize;
        // The spill was written by this process from chunks of at most the reader's chunk size.
        self.buf.resize(n * 24, 0);
        self.reader
            .read_exact(&mut self.buf)
            .map_err(|e| CloudError::io(&self.path, e))?;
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
