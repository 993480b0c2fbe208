//! Ply reader (not implemented yet: every open fails with a clear error).

use std::path::Path;

use super::{CloudError, Format, PointChunk, PointSource, SourceInfo};

/// Streaming Ply reader.
#[derive(Debug)]
pub struct PlySource {
    info: SourceInfo,
}

impl PlySource {
    /// Opens the file and reads its header.
    pub fn open(path: &Path) -> Result<Self, CloudError> {
        Err(CloudError::invalid(
            path,
            Format::Ply,
            "this format is not supported yet",
        ))
    }
}

impl PointSource for PlySource {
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
