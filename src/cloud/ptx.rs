//! Ptx reader (not implemented yet: every open fails with a clear error).

use std::path::Path;

use super::{CloudError, Format, PointChunk, PointSource, SourceInfo};

/// Streaming Ptx reader.
#[derive(Debug)]
pub struct PtxSource {
    info: SourceInfo,
}

impl PtxSource {
    /// Opens the file and reads its header.
    pub fn open(path: &Path) -> Result<Self, CloudError> {
        Err(CloudError::invalid(
            path,
            Format::Ptx,
            "this format is not supported yet",
        ))
    }
}

impl PointSource for PtxSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn next_chunk(
        &mut self,
        chunk: &mut PointChunk,
        _max_points: usize,
    ) -> Result<bool, CloudError> {
        chunk.xyz.clear();
        Ok(false)
    }
}
