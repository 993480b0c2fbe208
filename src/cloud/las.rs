//! LAS 1.0–1.4 and LAZ reader (not implemented yet).

use std::path::Path;

use super::{CloudError, Format, PointChunk, PointSource, SourceInfo};

/// True when a LAS header's point data format byte (offset 104) has the LASzip compression bits
/// set (bit 7, or bit 6 in some older writers).
pub fn is_compressed_header(head: &[u8]) -> bool {
    head.get(104).is_some_and(|b| b & 0xC0 != 0)
}

/// Streaming LAS/LAZ reader.
#[derive(Debug)]
pub struct LasSource {
    info: SourceInfo,
}

impl LasSource {
    /// Opens the file and reads its header.
    pub fn open(path: &Path) -> Result<Self, CloudError> {
        Err(CloudError::invalid(
            path,
            Format::Las,
            "this format is not supported yet",
        ))
    }
}

impl PointSource for LasSource {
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
