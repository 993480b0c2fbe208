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
    /// Points per scan, in scan order.
    scans: Vec<Vec<[f64; 3]>>,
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
            scans: scans.into_iter().map(|s| s.0).collect(),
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
