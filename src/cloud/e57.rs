//! E57 reader (not implemented yet: every open fails with a clear error).

use std::path::Path;

use super::{CloudError, Format, PointChunk, PointSource, SourceInfo};

/// Streaming E57 reader.
#[derive(Debug)]
pub struct E57Source {
    info: SourceInfo,
}

impl E57Source {
    /// Opens the file and reads its header.
    pub fn open(path: &Path) -> Result<Self, CloudError> {
        Err(CloudError::invalid(
            path,
            Format::E57,
            "this format is not supported yet",
        ))
    }
}

impl PointSource for E57Source {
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
