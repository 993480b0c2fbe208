//! Ascii reader (not implemented yet: every open fails with a clear error).

use std::path::Path;

use super::{CloudError, Format, PointChunk, PointSource, SourceInfo};

/// Streaming Ascii reader.
#[derive(Debug)]
pub struct AsciiSource {
    info: SourceInfo,
}

impl AsciiSource {
    /// Opens the file and reads its header.
    pub fn open(path: &Path, xyz_columns: Option<[usize; 3]>) -> Result<Self, CloudError> {
        let _ = xyz_columns;
        Err(CloudError::invalid(
            path,
            Format::Ascii,
            "this format is not supported yet",
        ))
    }
}

impl PointSource for AsciiSource {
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
