//! LAS 1.0–1.4, LAZ and COPC reader.
//!
//! In: a path to an ASPRS LAS file (versions 1.0–1.4, point data formats 0–10), uncompressed or
//! LASzip-compressed (LAZ; COPC files are LAZ files with variable-size chunks and read the same).
//! Out: a [`LasSource`] that streams the points as f64 world coordinates (the header's scale and
//! offset applied), and a [`SourceInfo`] with the declared count and, when the file carries a
//! trustworthy one, the acquisition time.
//!
//! The header and VLRs are parsed here, with every field that sizes a read or a buffer checked
//! against the file size first. Uncompressed point records are read in large blocks and only the
//! i32 X/Y/Z at record offsets 0/4/8 are decoded, which is several times faster than decoding
//! whole points (the algorithm reads each file two to four times). Compressed records are
//! decompressed by the `laz` crate (the decoder behind `las`); its chunk table and chunk headers
//! are checked here before the decoder sees them, because it sizes buffers from them.

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

use chrono::{DateTime, TimeDelta, Utc};
use laz::laszip::ChunkTable;
use laz::{LasZipDecompressor, LazVlr, ParLasZipDecompressor};

use super::{CloudError, Format, PointChunk, PointSource, ScanInfo, SourceInfo};

/// The four bytes every LAS file starts with.
const SIGNATURE: &[u8; 4] = b"LASF";

/// Header sizes by version (LAS 1.0–1.2: 227 bytes; 1.3 adds the waveform offset; 1.4 adds EVLRs
/// and 64-bit counts).
const HEADER_SIZE_1_0: usize = 227;
const HEADER_SIZE_1_3: usize = 235;
const HEADER_SIZE_1_4: usize = 375;

/// Size of a VLR header: reserved u16, user id [u8; 16], record id u16, length u16,
/// description [u8; 32].
const VLR_HEADER_SIZE: u64 = 54;

/// Bytes per block read from an uncompressed file: 128 KiB (4 369 format-6 records) stays in L2
/// cache between the read and the decode. Records of up to 65 535 bytes still make a
/// block of at least one record.
const LAS_BLOCK_BYTES: usize = 128 << 10;

/// Records per block of an uncompressed file, at most; also the smallest LAZ block.
const LAS_BLOCK_POINTS: usize = 65_536;

/// Upper bound of the decompressed bytes of one LAZ chunk (3.7 M points of format 7). The LAZ
/// decoder allocates a whole chunk at a time; LASzip writers use 50 000 points per chunk and
/// COPC nodes hold far fewer than this bound, so only forged chunk sizes exceed it.
const MAX_LAZ_CHUNK_BYTES: u64 = 128 << 20;

/// Upper bound of one LAZ block (the records decompressed per decoder call).
const MAX_LAZ_BLOCK_BYTES: u64 = 32 << 20;

/// The LASzip VLR: user id and record id.
const LASZIP_USER_ID: &[u8] = b"laszip encoded";
const LASZIP_RECORD_ID: u16 = 22204;

/// Unix time of the GPS epoch, 1980-01-06T00:00:00Z.
const GPS_EPOCH_UNIX_S: i64 = 315_964_800;

/// GPS time runs ahead of UTC by the leap seconds inserted since 1980: 18 s since 2017-01-01
/// (none announced since). A fixed 18 s makes scans from before 2017 read up to a few seconds
/// late (17 s in 2015–2016, 13 s in 1999–2005), which is far below the days between epochs.
const GPS_MINUS_UTC_S: f64 = 18.0;

/// "Adjusted standard GPS time" stores GPS seconds minus 10^9.
const ADJUSTED_GPS_OFFSET_S: f64 = 1.0e9;

/// GPS times accepted as an acquisition time: 1980 to about 2100 (3.8·10^9 s after the GPS
/// epoch). Anything outside is a corrupt or non-absolute value, not a date.
const MAX_GPS_SECONDS: f64 = 3.8e9;

/// True when a LAS header's point data format byte (offset 104) has the LASzip compression bits
/// set (bit 7, or bit 6 in some older writers).
pub fn is_compressed_header(head: &[u8]) -> bool {
    head.get(104).is_some_and(|b| b & 0xC0 != 0)
}

/// Tells LAS from LAZ by the compression bits of the point format byte of a file that starts
/// with `LASF`; the extension plays no part. A file too short to hold that byte counts as LAS
/// (opening it then reports the truncation).
pub fn detect_las_or_laz(path: &Path) -> Result<Format, CloudError> {
    let mut file = File::open(path).map_err(|e| CloudError::io(path, e))?;
    let mut head = [0u8; 105];
    let n = read_up_to(&mut file, &mut head).map_err(|e| CloudError::io(path, e))?;
    Ok(if is_compressed_header(&head[..n]) {
        Format::Laz
    } else {
        Format::Las
    })
}

/// Minimum record length of each point data format 0–10 (LAS 1.4 R15, table 7 onwards).
const MIN_RECORD_LEN: [u16; 11] = [20, 28, 26, 34, 57, 63, 30, 36, 38, 59, 67];

/// Byte offset of the GPS time inside a record, for the formats that have one.
fn gps_time_offset(point_format: u8) -> Option<usize> {
    match point_format {
        1 | 3 | 4 | 5 => Some(20),
        6..=10 => Some(22),
        _ => None,
    }
}

/// The header fields the reader needs, already checked for consistency with the file.
#[derive(Debug, Clone)]
struct Header {
    global_encoding: u16,
    point_format: u8,
    compressed: bool,
    record_len: u16,
    offset_to_point_data: u64,
    points: u64,
    scale: [f64; 3],
    offset: [f64; 3],
}

/// Reads as many bytes as `buf` holds or the file has, retrying interrupted reads.
fn read_up_to(read: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match read.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

fn u16_at(b: &[u8], at: usize) -> u16 {
    let mut a = [0u8; 2];
    a.copy_from_slice(&b[at..at + 2]);
    u16::from_le_bytes(a)
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(a)
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

fn f64_at(b: &[u8], at: usize) -> f64 {
    f64::from_bits(u64_at(b, at))
}

/// Parses and checks the public header block. `head` holds the file's first bytes (up to 375),
/// `file_size` is the whole file's size.
fn parse_header(path: &Path, head: &[u8], file_size: u64) -> Result<Header, CloudError> {
    // Until the point format byte is read, errors say LAS; the format is fixed after that.
    let las = |reason: String| CloudError::invalid(path, Format::Las, reason);
    if head.len() < 4 || &head[..4] != SIGNATURE {
        return Err(las(
            "the file does not start with the LAS signature \"LASF\"".into(),
        ));
    }
    if head.len() < HEADER_SIZE_1_0 {
        return Err(las(format!(
            "the file ends inside the header: it has {} bytes, a LAS header at least {HEADER_SIZE_1_0}",
            head.len()
        )));
    }
    let version = (head[24], head[25]);
    if version.0 != 1 || version.1 > 4 {
        return Err(las(format!(
            "unsupported LAS version {}.{} (this reader knows 1.0 to 1.4)",
            version.0, version.1
        )));
    }
    let min_header = match version.1 {
        0..=2 => HEADER_SIZE_1_0,
        3 => HEADER_SIZE_1_3,
        _ => HEADER_SIZE_1_4,
    };
    let header_size = usize::from(u16_at(head, 94));
    if header_size < min_header {
        return Err(las(format!(
            "header size {header_size} is smaller than the {min_header} bytes of a LAS {}.{} header",
            version.0, version.1
        )));
    }
    if head.len() < min_header || (header_size as u64) > file_size {
        return Err(las(format!(
            "the file ends inside the header: it has {file_size} bytes, the header declares {header_size}"
        )));
    }
    let format_byte = head[104];
    let compressed = format_byte & 0xC0 != 0;
    let format = if compressed { Format::Laz } else { Format::Las };
    let bad = |reason: String| CloudError::invalid(path, format, reason);
    let point_format = format_byte & 0x3F;
    if point_format > 10 {
        return Err(bad(format!(
            "point data format {point_format} does not exist (LAS knows 0 to 10)"
        )));
    }
    let record_len = u16_at(head, 105);
    let min_len = MIN_RECORD_LEN[usize::from(point_format)];
    if record_len < min_len {
        return Err(bad(format!(
            "point record length {record_len} is shorter than the {min_len} bytes of point format {point_format}"
        )));
    }
    let offset_to_point_data = u64::from(u32_at(head, 96));
    if offset_to_point_data < header_size as u64 {
        return Err(bad(format!(
            "offset to point data {offset_to_point_data} lies inside the {header_size}-byte header"
        )));
    }
    if offset_to_point_data > file_size {
        return Err(bad(format!(
            "point data would start at byte {offset_to_point_data}, but the file has only {file_size} bytes (truncated?)"
        )));
    }
    let legacy = u64::from(u32_at(head, 107));
    let points = if version.1 >= 4 {
        // LAS 1.4 keeps the 32-bit legacy count for old readers and a 64-bit count; the legacy
        // one is zero when the count does not fit or the writer is not backward compatible.
        // A writer that filled only the legacy field is taken at its word (the size check
        // below still applies); two different non-zero counts are an error.
        let wide = u64_at(head, 247);
        match (legacy, wide) {
            (l, 0) => l,
            (0, w) => w,
            (l, w) if l == w => w,
            (l, w) => {
                return Err(bad(format!(
                    "the legacy point count {l} and the LAS 1.4 point count {w} disagree"
                )));
            }
        }
    } else {
        legacy
    };
    let scale = [f64_at(head, 131), f64_at(head, 139), f64_at(head, 147)];
    let offset = [f64_at(head, 155), f64_at(head, 163), f64_at(head, 171)];
    for (axis, (s, o)) in ["x", "y", "z"].iter().zip(scale.iter().zip(&offset)) {
        if !s.is_finite() || *s == 0.0 {
            return Err(bad(format!(
                "{axis} scale factor {s} is not a finite, non-zero number"
            )));
        }
        if !o.is_finite() {
            return Err(bad(format!("{axis} offset {o} is not finite")));
        }
        // Every i32 times the scale plus the offset stays finite when this bound is finite
        // (with a factor 2 of margin for rounding), so points need no per-point check.
        if !((2f64.powi(31) * s.abs() + o.abs()) * 2.0).is_finite() {
            return Err(bad(format!(
                "{axis} scale factor {s} and offset {o} overflow f64 for large coordinates"
            )));
        }
    }
    Ok(Header {
        global_encoding: u16_at(head, 6),
        point_format,
        compressed,
        record_len,
        offset_to_point_data,
        points,
        scale,
        offset,
    })
}

/// Walks the VLRs between the header and the point data; returns the LASzip VLR's data if there
/// is one. Every VLR must end before the point data starts.
fn find_laszip_vlr(
    path: &Path,
    format: Format,
    file: &mut BufReader<File>,
    header_size: u64,
    n_vlrs: u32,
    offset_to_point_data: u64,
) -> Result<Option<Vec<u8>>, CloudError> {
    let io = |e| CloudError::io(path, e);
    file.seek(SeekFrom::Start(header_size)).map_err(io)?;
    let mut pos = header_size;
    let mut found = None;
    for i in 0..n_vlrs {
        // Each VLR takes at least 54 bytes, so this loop ends before pos passes the point data
        // (at most 2^32 bytes in): a forged count cannot make it run long.
        if pos + VLR_HEADER_SIZE > offset_to_point_data {
            return Err(CloudError::invalid(
                path,
                format,
                format!(
                    "the header declares {n_vlrs} VLRs, but VLR {} would start at byte {pos}, past the point data at byte {offset_to_point_data}",
                    i + 1
                ),
            ));
        }
        let mut vh = [0u8; VLR_HEADER_SIZE as usize];
        file.read_exact(&mut vh).map_err(io)?;
        let user_id = &vh[2..18];
        let user_id = &user_id[..user_id.iter().position(|&b| b == 0).unwrap_or(16)];
        let record_id = u16_at(&vh, 18);
        let len = u16_at(&vh, 20);
        let end = pos + VLR_HEADER_SIZE + u64::from(len);
        if end > offset_to_point_data {
            return Err(CloudError::invalid(
                path,
                format,
                format!(
                    "VLR {} of {n_vlrs} ({len} bytes of data from byte {}) runs past the start of the point data at byte {offset_to_point_data}",
                    i + 1,
                    pos + VLR_HEADER_SIZE
                ),
            ));
        }
        if user_id == LASZIP_USER_ID && record_id == LASZIP_RECORD_ID && found.is_none() {
            let mut data = vec![0u8; usize::from(len)];
            file.read_exact(&mut data).map_err(io)?;
            found = Some(data);
        } else {
            file.seek_relative(i64::from(len)).map_err(io)?;
        }
        pos = end;
    }
    Ok(found)
}

/// The LASzip VLR fields the checks need (laz's own parse keeps some of them private).
#[derive(Debug)]
struct LaszipInfo {
    layered: bool,
    /// `None` for variable-size chunks (COPC and some writers).
    chunk_size: Option<u32>,
    /// For layered (LAS 1.4 formats) compression: the number of layer sizes each chunk header
    /// lists after its first raw point and point count.
    layers: u32,
}

/// Checks the LASzip VLR against the header: known compressor, canonical item types, sizes and
/// versions, and items that add up to the record length (the decoder relies on all of these).
fn check_laszip_vlr(
    path: &Path,
    header: &Header,
    data: &[u8],
) -> Result<(LaszipInfo, LazVlr), CloudError> {
    let bad = |reason: String| CloudError::invalid(path, Format::Laz, reason);
    if data.len() < 34 {
        return Err(bad(format!(
            "the LASzip VLR has {} bytes, fewer than the 34 of its fixed part",
            data.len()
        )));
    }
    let compressor = u16_at(data, 0);
    let coder = u16_at(data, 2);
    let chunk_size = u32_at(data, 12);
    let n_items = usize::from(u16_at(data, 32));
    if coder != 0 {
        return Err(bad(format!(
            "LASzip coder {coder} is unknown (only 0, arithmetic, exists)"
        )));
    }
    let layered = match compressor {
        2 => false,
        3 => true,
        1 => {
            return Err(bad(
                "LASzip point-wise compression without chunks (LASzip 1.x) is not supported; re-compress the file with a current LASzip"
                    .into(),
            ));
        }
        c => return Err(bad(format!("LASzip compressor type {c} is unknown"))),
    };
    if n_items == 0 || data.len() < 34 + 6 * n_items {
        return Err(bad(format!(
            "the LASzip VLR lists {n_items} items in {} bytes",
            data.len()
        )));
    }
    let mut total: u32 = 0;
    let mut layers: u32 = 0;
    for i in 0..n_items {
        let at = 34 + 6 * i;
        let (kind, size, version) = (u16_at(data, at), u16_at(data, at + 2), u16_at(data, at + 4));
        // (canonical size or None for "any non-zero size", layer count, layered family)
        let (want, n_layers, item_layered) = match kind {
            0 => (None, 0, false),     // extra bytes, formats 0–5
            6 => (Some(20), 0, false), // point 10
            7 => (Some(8), 0, false),  // GPS time
            8 => (Some(6), 0, false),  // RGB
            9 => (Some(29), 0, false), // wave packet 1.3
            10 => (Some(30), 9, true), // point 14: nine layers (xy/returns, z, class, ...)
            11 => (Some(6), 1, true),  // RGB 1.4
            12 => (Some(8), 2, true),  // RGB + NIR: an RGB and a NIR layer
            13 => (Some(29), 1, true), // wave packet 1.4
            14 => (None, -1, true),    // extra bytes 1.4: one layer per byte
            k => return Err(bad(format!("LASzip item type {k} is unknown"))),
        };
        if let Some(w) = want
            && size != w
        {
            return Err(bad(format!(
                "LASzip item {} (type {kind}) has size {size}, its type has {w}",
                i + 1
            )));
        }
        if size == 0 {
            return Err(bad(format!("LASzip item {} has size 0", i + 1)));
        }
        if i == 0 && kind != 6 && kind != 10 {
            return Err(bad(format!(
                "the first LASzip item has type {kind}, not a point (6 or 10)"
            )));
        }
        if item_layered != layered {
            return Err(bad(format!(
                "LASzip item {} (type {kind}) does not fit compressor type {compressor}",
                i + 1
            )));
        }
        let versions_ok = if layered {
            version == 3 || version == 4
        } else {
            version == 1 || version == 2
        };
        if !versions_ok {
            return Err(bad(format!(
                "LASzip item {} (type {kind}) has unsupported version {version}",
                i + 1
            )));
        }
        total += u32::from(size);
        layers += if n_layers < 0 {
            u32::from(size)
        } else {
            n_layers as u32
        };
    }
    if total != u32::from(header.record_len) {
        return Err(bad(format!(
            "the LASzip items add up to {total} bytes per point, the header's record length is {}",
            header.record_len
        )));
    }
    let chunk_size = match chunk_size {
        0 | u32::MAX => None,
        c => Some(c),
    };
    let vlr = LazVlr::read_from(data).map_err(|e| bad(format!("the LASzip VLR: {e}")))?;
    Ok((
        LaszipInfo {
            layered,
            chunk_size,
            layers,
        },
        vlr,
    ))
}

/// Checks the chunk table and chunk headers of a LAZ file before the decoder reads them, so the
/// decoder's buffers stay bounded by the file size and [`MAX_LAZ_CHUNK_BYTES`].
/// Leaves `file` at an unspecified position. Returns the largest chunk in points.
fn check_chunks(
    path: &Path,
    header: &Header,
    info: &LaszipInfo,
    vlr: &LazVlr,
    file: &mut BufReader<File>,
    file_size: u64,
) -> Result<u64, CloudError> {
    let bad = |reason: String| CloudError::invalid(path, Format::Laz, reason);
    let io = |e| CloudError::io(path, e);
    let rl = u64::from(header.record_len);
    let data_start = header.offset_to_point_data;
    // The compressed data starts with an i64 offset to the chunk table; writers that could not
    // seek back leave it invalid and put the offset in the file's last 8 bytes instead (the rule
    // the decoder follows too).
    if data_start + 8 > file_size {
        return Err(bad(format!(
            "the header declares {} points, but the file ends at the start of the point data (byte {file_size})",
            header.points
        )));
    }
    file.seek(SeekFrom::Start(data_start)).map_err(io)?;
    let mut b8 = [0u8; 8];
    file.read_exact(&mut b8).map_err(io)?;
    let mut table_at = i64::from_le_bytes(b8);
    if table_at <= data_start as i64 {
        file.seek(SeekFrom::End(-8)).map_err(io)?;
        file.read_exact(&mut b8).map_err(io)?;
        table_at = i64::from_le_bytes(b8);
    }
    let chunks_start = data_start + 8;
    if table_at <= data_start as i64 || (table_at as u64).saturating_add(8) > file_size {
        return Err(bad(format!(
            "the chunk table offset {table_at} is not inside the {file_size}-byte file (truncated?)"
        )));
    }
    let table_at = table_at as u64;
    if table_at < chunks_start {
        return Err(bad(format!(
            "the chunk table offset {table_at} lies before the compressed points at byte {chunks_start}"
        )));
    }
    file.seek(SeekFrom::Start(table_at + 4)).map_err(io)?;
    let mut b4 = [0u8; 4];
    file.read_exact(&mut b4).map_err(io)?;
    let n_chunks = u64::from(u32::from_le_bytes(b4));
    // Each chunk starts with its first point stored raw, so a chunk takes at least one record.
    let data_bytes = table_at - chunks_start;
    if n_chunks > data_bytes / rl {
        return Err(bad(format!(
            "the chunk table lists {n_chunks} chunks, but {data_bytes} bytes of compressed points hold at most {}",
            data_bytes / rl
        )));
    }
    file.seek(SeekFrom::Start(data_start)).map_err(io)?;
    let table = catch_unwind(AssertUnwindSafe(|| ChunkTable::read_from(&mut *file, vlr)))
        .map_err(|_| bad("the LAZ decoder failed on the chunk table".into()))?
        .map_err(|e| bad(format!("cannot read the chunk table: {e}")))?;
    let max_chunk_points = MAX_LAZ_CHUNK_BYTES / rl;
    if let Some(c) = info.chunk_size
        && u64::from(c) > max_chunk_points
    {
        return Err(bad(format!(
            "LAZ chunk size {c} points exceeds the {max_chunk_points} points ({} MiB) this reader accepts",
            MAX_LAZ_CHUNK_BYTES >> 20
        )));
    }
    let mut bytes: u64 = 0;
    let mut points: u64 = 0;
    let mut largest: u64 = 0;
    let mut chunk_header = Vec::new();
    for (i, entry) in table.as_ref().iter().enumerate() {
        if points >= header.points {
            break; // chunks after the declared points are never decoded
        }
        if entry.point_count > max_chunk_points {
            return Err(bad(format!(
                "LAZ chunk {i} claims {} points, more than the {max_chunk_points} this reader accepts",
                entry.point_count
            )));
        }
        let chunk_at = chunks_start + bytes;
        bytes = bytes.saturating_add(entry.byte_count);
        if bytes > data_bytes {
            return Err(bad(format!(
                "LAZ chunk {i} ends at byte {}, past the chunk table at byte {table_at}",
                chunks_start.saturating_add(bytes)
            )));
        }
        if info.layered {
            // A layered chunk starts with its first point raw, a u32 point count and a u32 size
            // per layer; the decoder allocates each layer's size before reading it.
            let head_len = rl + 4 + 4 * u64::from(info.layers);
            if entry.byte_count < head_len {
                return Err(bad(format!(
                    "LAZ chunk {i} has {} bytes, less than its {head_len}-byte chunk header",
                    entry.byte_count
                )));
            }
            chunk_header.resize(head_len as usize, 0);
            file.seek(SeekFrom::Start(chunk_at)).map_err(io)?;
            file.read_exact(&mut chunk_header).map_err(io)?;
            let layers: u64 = chunk_header[(rl + 4) as usize..]
                .chunks_exact(4)
                .map(|b| u64::from(u32_at(b, 0)))
                .sum();
            if layers > entry.byte_count - head_len {
                return Err(bad(format!(
                    "LAZ chunk {i} declares {layers} bytes of layers, but holds only {}",
                    entry.byte_count - head_len
                )));
            }
        }
        points = points.saturating_add(entry.point_count);
        largest = largest.max(entry.point_count);
    }
    if points < header.points {
        return Err(bad(format!(
            "the header declares {} points, but the chunk table holds only {points} (in {n_chunks} chunks)",
            header.points
        )));
    }
    Ok(largest)
}

/// Which LAZ decoder [`LasSource::open_with`] uses.
///
/// Parallel is the default. On two idle cores it decodes a pair of 5 M point format-6 files
/// (14 MB each) for `analyze` in 1.65 s against 2.45 s sequentially, for the same CPU time; on a
/// machine busy with other work it gains nothing (measured earlier: 2.0–2.2 s parallel against
/// 1.75–1.9 s for one file), so a site server shared with heavy jobs may prefer sequential.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LazDecoding {
    /// Decompress on the calling thread only.
    Sequential,
    /// Decompress several chunks at once on the rayon pool: worth it only when cores are idle.
    #[default]
    Parallel,
}

/// The LAZ decoder, parallel or sequential.
enum LazDecoder {
    Parallel(ParLasZipDecompressor<BufReader<File>>),
    Sequential(LasZipDecompressor<'static, BufReader<File>>),
}

/// Where the point records come from.
enum Backend {
    /// Uncompressed records, read straight from the file.
    Las(File),
    /// Compressed records.
    Laz(Box<LazDecoder>),
    /// No points, or reading stopped at an error.
    Done,
}

/// Decodes `bytes` (whole records of `record_len`, at least 12 bytes each) into world
/// coordinates: X, Y, Z are the record's first three little-endian i32.
#[inline]
fn decode_xyz(
    bytes: &[u8],
    record_len: usize,
    scale: [f64; 3],
    offset: [f64; 3],
    out: &mut Vec<[f64; 3]>,
) {
    // `chunks_exact` has an exact length, so `extend` writes without per-point capacity checks.
    // (Written this way on purpose: a loop over the three 4-byte fields measured 16 times slower.)
    out.extend(bytes.chunks_exact(record_len).map(|r| {
        let h = r.first_chunk::<12>().copied().unwrap_or([0; 12]);
        let x = i32::from_le_bytes([h[0], h[1], h[2], h[3]]);
        let y = i32::from_le_bytes([h[4], h[5], h[6], h[7]]);
        let z = i32::from_le_bytes([h[8], h[9], h[10], h[11]]);
        [
            f64::from(x) * scale[0] + offset[0],
            f64::from(y) * scale[1] + offset[1],
            f64::from(z) * scale[2] + offset[2],
        ]
    }));
}

/// The acquisition time from a record's GPS time, when the header says the times are adjusted
/// standard GPS time (global encoding bit 0) and the value is a plausible, non-zero time.
/// GPS week time (bit 0 clear) restarts every week and says nothing about the date.
fn acquisition_time(header: &Header, first_record: &[u8]) -> Option<DateTime<Utc>> {
    if header.global_encoding & 1 == 0 {
        return None;
    }
    let at = gps_time_offset(header.point_format)?;
    let t = f64::from_le_bytes(first_record.get(at..at + 8)?.try_into().ok()?);
    if t == 0.0 || !t.is_finite() {
        return None; // many exports write zeros
    }
    let gps_s = t + ADJUSTED_GPS_OFFSET_S;
    if !(0.0..MAX_GPS_SECONDS).contains(&gps_s) {
        return None;
    }
    let utc_s = gps_s - GPS_MINUS_UTC_S;
    let micros = (utc_s * 1e6).round() as i64;
    DateTime::from_timestamp(GPS_EPOCH_UNIX_S, 0)?
        .checked_add_signed(TimeDelta::microseconds(micros))
}

/// Streaming LAS/LAZ reader.
///
/// Memory stays bounded whatever the header says: one block of records (512 KiB for LAS; for
/// LAZ at most 32 MiB, plus the decoder's copy of the compressed chunks in the block and the
/// rest of one chunk of at most 128 MiB).
pub struct LasSource {
    info: SourceInfo,
    scale: [f64; 3],
    offset: [f64; 3],
    record_len: usize,
    /// Records in a block read or decompressed at once.
    block_points: usize,
    /// Points not yet read into `buf`.
    unread: u64,
    /// Points handed out so far.
    delivered: u64,
    /// Raw records of the current block, `buf[pos..end]` not yet decoded.
    buf: Vec<u8>,
    pos: usize,
    end: usize,
    backend: Backend,
    /// Byte offset of the first point record.
    data_start: u64,
}

impl std::fmt::Debug for LasSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LasSource")
            .field("info", &self.info)
            .field("record_len", &self.record_len)
            .field("delivered", &self.delivered)
            .field("unread", &self.unread)
            .finish_non_exhaustive()
    }
}

impl LasSource {
    /// Opens the file, reads and checks its header and VLRs (and for LAZ the chunk table), and
    /// reads the first point's GPS time when it can give the acquisition time.
    pub fn open(path: &Path) -> Result<Self, CloudError> {
        Self::open_with(path, LazDecoding::default())
    }

    /// Opens like [`LasSource::open`], with the given LAZ decoder (uncompressed files are read
    /// the same either way).
    pub fn open_with(path: &Path, decoding: LazDecoding) -> Result<Self, CloudError> {
        Self::open_inner(path, decoding, true)
    }

    /// `read_time`: read the first block now to look at the first point's GPS time.
    fn open_inner(path: &Path, decoding: LazDecoding, read_time: bool) -> Result<Self, CloudError> {
        let io = |e| CloudError::io(path, e);
        let mut file = File::open(path).map_err(io)?;
        let file_size = file.metadata().map_err(io)?.len();
        let mut head = [0u8; HEADER_SIZE_1_4];
        let n = read_up_to(&mut file, &mut head).map_err(io)?;
        let header = parse_header(path, &head[..n], file_size)?;
        let format = if header.compressed {
            Format::Laz
        } else {
            Format::Las
        };
        let record_len = usize::from(header.record_len);
        let rl = u64::from(header.record_len);

        let mut reader = BufReader::new(file);
        let laszip = find_laszip_vlr(
            path,
            format,
            &mut reader,
            u64::from(u16_at(&head, 94)),
            u32_at(&head, 100),
            header.offset_to_point_data,
        )?;

        let block_points;
        let backend = if header.compressed {
            let data = laszip.ok_or_else(|| {
                CloudError::invalid(
                    path,
                    format,
                    "the point format is marked compressed, but the file has no LASzip VLR",
                )
            })?;
            let (info, vlr) = check_laszip_vlr(path, &header, &data)?;
            if header.points == 0 {
                block_points = 1;
                Backend::Done
            } else {
                let largest = check_chunks(path, &header, &info, &vlr, &mut reader, file_size)?;
                // The parallel decoder only spreads work when a request spans several chunks:
                // ask it for two chunks per thread, within a fixed bound.
                let threads = match decoding {
                    LazDecoding::Parallel => rayon::current_num_threads().max(1) as u64,
                    LazDecoding::Sequential => 0,
                };
                let wanted = (2 * threads * largest).max(LAS_BLOCK_POINTS as u64);
                block_points = wanted.min(MAX_LAZ_BLOCK_BYTES / rl).max(1) as usize;
                reader
                    .seek(SeekFrom::Start(header.offset_to_point_data))
                    .map_err(io)?;
                let decoder = catch_unwind(AssertUnwindSafe(|| {
                    if decoding == LazDecoding::Parallel {
                        ParLasZipDecompressor::new(reader, vlr).map(LazDecoder::Parallel)
                    } else {
                        LasZipDecompressor::new(reader, vlr).map(LazDecoder::Sequential)
                    }
                }))
                .map_err(|_| {
                    CloudError::invalid(path, format, "the LAZ decoder failed while opening")
                })?
                .map_err(|e| {
                    CloudError::invalid(path, format, format!("cannot start decompressing: {e}"))
                })?;
                Backend::Laz(Box::new(decoder))
            }
        } else {
            let available = (file_size - header.offset_to_point_data) / rl;
            if header.points > available {
                return Err(CloudError::invalid(
                    path,
                    format,
                    format!(
                        "truncated: the header declares {} points of {rl} bytes, but the file holds only {available} after byte {}",
                        header.points, header.offset_to_point_data
                    ),
                ));
            }
            block_points = (LAS_BLOCK_BYTES / record_len).clamp(1, LAS_BLOCK_POINTS);
            let mut file = reader.into_inner();
            file.seek(SeekFrom::Start(header.offset_to_point_data))
                .map_err(io)?;
            if header.points == 0 {
                Backend::Done
            } else {
                Backend::Las(file)
            }
        };

        let mut source = LasSource {
            info: SourceInfo {
                path: path.to_path_buf(),
                format,
                declared_points: Some(header.points),
                scans: vec![ScanInfo {
                    points: Some(header.points),
                    origin: None,
                }],
                acquired_at: None,
            },
            scale: header.scale,
            offset: header.offset,
            record_len,
            block_points,
            unread: header.points,
            delivered: 0,
            buf: Vec::new(),
            pos: 0,
            end: 0,
            backend,
            data_start: header.offset_to_point_data,
        };
        let gps_possible =
            header.global_encoding & 1 == 1 && gps_time_offset(header.point_format).is_some();
        if read_time && gps_possible && header.points > 0 {
            // The first block is read now (and kept) to look at the first point's GPS time.
            source.refill(usize::MAX)?;
            source.info.acquired_at =
                acquisition_time(&header, &source.buf[..record_len.min(source.end)]);
        }
        Ok(source)
    }

    /// Opens only the records `first .. first + count` of an uncompressed file (clamped to the
    /// declared points), so that several readers can share the file's points between them.
    /// Compressed files cannot be entered in the middle: `None`.
    pub fn open_range(path: &Path, first: u64, count: u64) -> Result<Option<Self>, CloudError> {
        // Only the range starting at the first point reads the acquisition time (its block is
        // then the range's own first block).
        let mut s = Self::open_inner(path, LazDecoding::Sequential, first == 0)?;
        let total = s.info.declared_points.unwrap_or(0);
        let first = first.min(total);
        let count = count.min(total - first);
        let record_len = s.record_len as u64;
        let data_start = s.data_start;
        let path = s.info.path.clone();
        match &mut s.backend {
            Backend::Las(file) => {
                if first == 0 {
                    s.keep_first(count);
                } else {
                    file.seek(SeekFrom::Start(data_start + first * record_len))
                        .map_err(|e| CloudError::io(&path, e))?;
                    s.unread = count;
                    s.delivered = first;
                    s.pos = 0;
                    s.end = 0;
                }
                Ok(Some(s))
            }
            Backend::Done if s.info.format == Format::Las => Ok(Some(s)),
            _ => Ok(None),
        }
    }

    /// Limits a reader that has not handed out any point yet to the first `count` points.
    pub fn keep_first(&mut self, count: u64) {
        if self.delivered > 0 || !matches!(self.backend, Backend::Las(_)) {
            return;
        }
        // A block may already be in `buf`: keep what lies inside the range.
        let record_len = self.record_len as u64;
        let held = ((self.end - self.pos) as u64 / record_len).min(count);
        self.end = self.pos + (held * record_len) as usize;
        self.unread = (count - held).min(self.unread);
    }

    /// Stops reading after an error: no more points, nothing buffered.
    fn stop(&mut self) {
        self.backend = Backend::Done;
        self.unread = 0;
        self.pos = 0;
        self.end = 0;
    }

    /// Reads the next block of records into `buf`: for uncompressed records at most `want` of
    /// them (but not fewer than an eighth of a block), so that a pass that skips through the
    /// file does not read a whole block for a few records.
    fn refill(&mut self, want: usize) -> Result<(), CloudError> {
        let mut n = self.unread.min(self.block_points as u64) as usize;
        if matches!(self.backend, Backend::Las(_)) {
            n = n.min(want.max(self.block_points / 8).max(1));
        }
        let bytes = n * self.record_len;
        if self.buf.len() < bytes {
            self.buf.resize(bytes, 0);
        }
        let first = self.delivered + (self.end - self.pos) as u64;
        let declared = self.info.declared_points.unwrap_or(0);
        let result = match &mut self.backend {
            Backend::Done => Ok(()),
            Backend::Las(file) => file.read_exact(&mut self.buf[..bytes]).map_err(|e| {
                if e.kind() == std::io::ErrorKind::UnexpectedEof {
                    CloudError::invalid(
                        &self.info.path,
                        Format::Las,
                        format!(
                            "the file ended while reading points {first} to {} of {declared} (it shrank after opening?)",
                            first + n as u64
                        ),
                    )
                } else {
                    CloudError::io(&self.info.path, e)
                }
            }),
            Backend::Laz(decoder) => {
                let out = &mut self.buf[..bytes];
                let r = catch_unwind(AssertUnwindSafe(|| match decoder.as_mut() {
                    LazDecoder::Parallel(d) => d.decompress_many(out).map_err(|e| e.to_string()),
                    LazDecoder::Sequential(d) => {
                        d.decompress_many(out).map_err(|e| e.to_string())
                    }
                }));
                let reason = match r {
                    Ok(Ok(())) => None,
                    Ok(Err(e)) => Some(e),
                    Err(_) => Some("the LAZ decoder failed on corrupt data".to_string()),
                };
                match reason {
                    None => Ok(()),
                    Some(e) => Err(CloudError::invalid(
                        &self.info.path,
                        Format::Laz,
                        format!(
                            "cannot decompress points {first} to {} of {declared}: {e}",
                            first + n as u64
                        ),
                    )),
                }
            }
        };
        if let Err(e) = result {
            self.stop();
            return Err(e);
        }
        self.unread -= n as u64;
        self.pos = 0;
        self.end = bytes;
        Ok(())
    }
}

impl PointSource for LasSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn next_chunk(
        &mut self,
        chunk: &mut PointChunk,
        max_points: usize,
    ) -> Result<bool, CloudError> {
        chunk.xyz.clear();
        chunk.scan = 0;
        let want = max_points.max(1);
        // Blocks are small (L2-sized for LAS), so a chunk may take several of them.
        while chunk.xyz.len() < want {
            if self.pos == self.end {
                if self.unread == 0 {
                    break;
                }
                self.refill(want - chunk.xyz.len())?;
            }
            let n = (want - chunk.xyz.len()).min((self.end - self.pos) / self.record_len);
            let stop = self.pos + n * self.record_len;
            decode_xyz(
                &self.buf[self.pos..stop],
                self.record_len,
                self.scale,
                self.offset,
                &mut chunk.xyz,
            );
            self.pos = stop;
            self.delivered += n as u64;
        }
        Ok(!chunk.xyz.is_empty())
    }

    /// Uncompressed records: the ones already read are passed over in the buffer, the rest by
    /// moving the file position. Compressed records cannot be skipped (0).
    fn skip_points(&mut self, n: u64) -> Result<u64, CloudError> {
        let Backend::Las(file) = &mut self.backend else {
            return Ok(0);
        };
        let record_len = self.record_len as u64;
        let buffered = ((self.end - self.pos) as u64 / record_len).min(n);
        self.pos += (buffered * record_len) as usize;
        let rest = (n - buffered).min(self.unread);
        if rest > 0 {
            // (rest * record_len is below the file size, which fits an i64.)
            if let Err(e) = file.seek(SeekFrom::Current((rest * record_len) as i64)) {
                let e = CloudError::io(&self.info.path, e);
                self.stop();
                return Err(e);
            }
            self.unread -= rest;
        }
        self.delivered += buffered + rest;
        Ok(buffered + rest)
    }
}
