//! E57 (ASTM E2807) reader and writer.
//!
//! In: an `.e57` file with any number of scans (`data3D` entries), Cartesian or spherical
//! coordinates in any of the standard encodings. Out: an [`E57Source`] that streams the points
//! in the file's world frame (each scan's pose applied), one scan after the other, skipping
//! invalid points; its [`SourceInfo`] lists every scan with its record count and its scanner
//! position, and the acquisition time of the first scan that has one.
//!
//! The writer ([`write()`]) produces files this reader (and other E57 software) reads: one
//! `data3D` entry per [`WriterScan`], double-precision Cartesian coordinates, an optional pose
//! and acquisition time per scan.
//!
//! # Defences against bad files
//! - The 48-byte header is read and checked here before the `e57` crate sees the file: the
//!   signature, version 1.0, the 1024-byte page size, the physical length against the real file
//!   size (a truncated file fails here), and the XML section's offset and length against the
//!   bytes that actually follow it. A header that claims a 4 GB XML section in a small file is
//!   rejected before anything is allocated for it; the crate itself would also refuse XML larger
//!   than [`MAX_XML_BYTES`], but only after the allocation-free check here has already said why.
//! - The XML section is then scanned byte by byte, page by page, before the crate parses it:
//!   more than [`MAX_XML_NAMESPACES`] namespace declarations, elements nested deeper than
//!   [`MAX_XML_DEPTH`], or a document type declaration are refused. The XML parser copies the
//!   namespaces in scope into every element that declares one, so a few hundred KB of nested
//!   declarations would otherwise take minutes and, at a few MB, hours and gigabytes.
//! - Each scan's record count times its record size (in bits, from the prototype) must fit in
//!   the file, and so must the sum over all scans. A prototype whose every field is constant
//!   (zero bits) is refused: the crate would generate such points without reading anything,
//!   without end.
//! - Each scan with records must have its own binary section: the section header is read here,
//!   the section must lie inside the file with its point data inside it, and no two scans'
//!   sections may overlap. Scans pointing at one section would each deliver its points again.
//! - While reading, the bytes the crate has pulled from the file are compared with the records it
//!   has delivered. The crate decodes each stream of a data packet into a queue and only yields
//!   a point once every queue has a value; a crafted file that feeds one stream and starves
//!   another would grow that queue with the file. More than 5 % plus 1 MiB beyond the bytes the
//!   delivered records need stops the read with an error. Known writers (libE57Format, the
//!   `e57` crate) fill packets of about 64 KiB with every stream in proportion and stay within
//!   1 %. What a crafted file can still make the crate queue is bounded by that allowance: at
//!   worst 128 bytes of queue per byte of 1-bit fields, so about 6× the file size plus 128 MiB.
//!
//! # What is held in memory
//! The XML section is held whole while the file is open (the crate parses it into a document;
//! at most [`MAX_XML_BYTES`]), as are the per-scan descriptors. Points stream packet by packet:
//! the crate's simple iterator decodes one data packet (at most 64 KiB of the file) at a time,
//! and this reader hands them on in chunks of the caller's size.
//!
//! # Threads
//! The crate's point iterator borrows its reader, so both cannot live in one struct. Each open
//! file therefore gets one worker thread that owns the crate's reader and fills the caller's
//! buffer on request; the two hand the buffer back and forth through one-slot channels, so at
//! most one chunk is in flight and no point is decoded ahead of the caller. A panic inside the crate ends only the worker, and the caller gets an
//! error naming the file instead.
//!
//! # Time
//! E57 stores times as GPS seconds since 1980-01-06T00:00:00Z. GPS time has no leap seconds, UTC
//! does: [`gps_seconds_to_utc`] subtracts the GPS−UTC offset in force at that instant, from a
//! table of the 18 leap seconds from 1981-07-01 to 2017-01-01 (none has been inserted since).
//! A time after the table's end assumes the offset stays 18 s: a leap second announced later
//! would make such times 1 s late, which does not matter for epochs taken days apart. An
//! instant inside a leap second (23:59:60) maps to the following midnight.

use std::cell::Cell;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;

use chrono::{DateTime, TimeZone, Utc};
use e57::{CartesianCoordinate, PointCloud, Record, RecordDataType, RecordName, RecordValue};

use super::{CloudError, Format, PointChunk, PointSource, ScanInfo, SourceInfo, check_finite};

/// Size of the E57 file header, bytes (ASTM E2807 §7: signature, version, lengths, page size).
const HEADER_BYTES: usize = 48;
/// The only page size the `e57` crate (and every known writer) supports, bytes.
const PAGE_BYTES: u64 = 1024;
/// Payload bytes of a page: each page ends with a 4-byte CRC32C checksum.
const PAGE_PAYLOAD_BYTES: u64 = PAGE_BYTES - 4;
/// Largest XML section accepted, bytes: the `e57` crate's own limit (50 MiB), checked here
/// first so the error is ours and nothing is allocated for a larger claim.
pub const MAX_XML_BYTES: u64 = 50 * 1024 * 1024;
/// Bytes the crate may read beyond what the delivered records need before the read is stopped
/// (see the module docs): 16 data packets of 64 KiB, plus a page.
const READ_AHEAD_SLACK_BYTES: f64 = 1024.0 * 1024.0;
/// Relative allowance for packet headers, page checksums (0.4 %) and alignment on top of the
/// records' own bytes. Files of libE57Format and the `e57` crate, with packets of about 64 KiB,
/// spend about 0.5 %.
const READ_OVERHEAD_FACTOR: f64 = 1.05;
/// Most namespace declarations (`xmlns` and `xmlns:prefix` attributes) accepted in the XML
/// section. Real files declare a handful: the E57 namespace and one per extension. The XML
/// parser copies every namespace in scope into each element that declares one, so many nested
/// declarations cost time cubic and memory quadratic in their number.
pub const MAX_XML_NAMESPACES: u32 = 64;
/// Deepest element nesting accepted in the XML section. Real files nest about 10 levels; a
/// nesting far deeper is not an E57 document and is refused before the XML parser spends time
/// and memory on it.
pub const MAX_XML_DEPTH: u32 = 256;
/// Logical bytes of the XML section scanned at a time.
const XML_SCAN_BYTES: usize = 64 * 1024;

/// GPS epoch (1980-01-06T00:00:00Z) as Unix seconds.
const GPS_EPOCH_UNIX_S: i64 = 315_964_800;
/// Leap seconds: (UTC instant as Unix seconds from which the offset applies, GPS−UTC in seconds
/// from then on). IERS Bulletin C; the last one was inserted at the end of 2016.
const LEAP_SECONDS: [(i64, i64); 18] = [
    (362_793_600, 1),    // 1981-07-01
    (394_329_600, 2),    // 1982-07-01
    (425_865_600, 3),    // 1983-07-01
    (489_024_000, 4),    // 1985-07-01
    (567_993_600, 5),    // 1988-01-01
    (631_152_000, 6),    // 1990-01-01
    (662_688_000, 7),    // 1991-01-01
    (709_948_800, 8),    // 1992-07-01
    (741_484_800, 9),    // 1993-07-01
    (773_020_800, 10),   // 1994-07-01
    (820_454_400, 11),   // 1996-01-01
    (867_715_200, 12),   // 1997-07-01
    (915_148_800, 13),   // 1999-01-01
    (1_136_073_600, 14), // 2006-01-01
    (1_230_768_000, 15), // 2009-01-01
    (1_341_100_800, 16), // 2012-07-01
    (1_435_708_800, 17), // 2015-07-01
    (1_483_228_800, 18), // 2017-01-01
];
/// GPS seconds beyond which a time is taken as garbage rather than a date (about year 2200).
const MAX_PLAUSIBLE_GPS_S: f64 = 7.0e9;

/// Converts E57 / GPS time (seconds since 1980-01-06T00:00:00Z, no leap seconds) to UTC.
///
/// Returns `None` for values that cannot be a real acquisition time: not finite, zero or
/// negative (many writers leave the field at 0), or after about the year 2200. See the module
/// docs for the leap-second handling.
pub fn gps_seconds_to_utc(gps_s: f64) -> Option<DateTime<Utc>> {
    if !gps_s.is_finite() || gps_s <= 0.0 || gps_s > MAX_PLAUSIBLE_GPS_S {
        return None;
    }
    let whole = gps_s.floor();
    let frac_ns = ((gps_s - whole) * 1e9).round().min(999_999_999.0) as u32;
    let gps_continuous = GPS_EPOCH_UNIX_S + whole as i64;
    let offset = LEAP_SECONDS
        .iter()
        .rev()
        .find(|(utc, n)| gps_continuous >= utc + n)
        .map_or(0, |(_, n)| *n);
    Utc.timestamp_opt(gps_continuous - offset, frac_ns).single()
}

/// Converts a UTC time to E57 / GPS seconds since 1980-01-06T00:00:00Z (inverse of
/// [`gps_seconds_to_utc`] for times after the GPS epoch).
pub fn utc_to_gps_seconds(t: DateTime<Utc>) -> f64 {
    let unix = t.timestamp();
    let offset = LEAP_SECONDS
        .iter()
        .rev()
        .find(|(utc, _)| unix >= *utc)
        .map_or(0, |(_, n)| *n);
    (unix - GPS_EPOCH_UNIX_S + offset) as f64 + f64::from(t.timestamp_subsec_nanos()) * 1e-9
}

/// A rigid-body pose: local (scanner) coordinates to world coordinates, `world = R·local + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Rotation as a unit quaternion `[w, x, y, z]` (E57 order; normalised on use).
    pub rotation: [f64; 4],
    /// Translation `t`, metres, world frame: the scanner's position.
    pub translation_m: [f64; 3],
}

impl Pose {
    /// No rotation, no translation.
    pub fn identity() -> Self {
        Self {
            rotation: [1.0, 0.0, 0.0, 0.0],
            translation_m: [0.0; 3],
        }
    }

    /// A pure translation: the scanner stands at `origin_m` (world, metres), axes unrotated.
    pub fn at(origin_m: [f64; 3]) -> Self {
        Self {
            rotation: [1.0, 0.0, 0.0, 0.0],
            translation_m: origin_m,
        }
    }

    /// The rotation matrix `R` (row-major) of the normalised quaternion, or `None` when the
    /// quaternion or translation is not finite or the quaternion is (near) zero.
    pub fn rotation_matrix(&self) -> Option<[[f64; 3]; 3]> {
        let [w, x, y, z] = self.rotation;
        let n = (w * w + x * x + y * y + z * z).sqrt();
        if !n.is_finite() || n < 1e-9 || !self.translation_m.iter().all(|v| v.is_finite()) {
            return None;
        }
        let (w, x, y, z) = (w / n, x / n, y / n, z / n);
        Some([
            [
                1.0 - 2.0 * (y * y + z * z),
                2.0 * (x * y - w * z),
                2.0 * (x * z + w * y),
            ],
            [
                2.0 * (x * y + w * z),
                1.0 - 2.0 * (x * x + z * z),
                2.0 * (y * z - w * x),
            ],
            [
                2.0 * (x * z - w * y),
                2.0 * (y * z + w * x),
                1.0 - 2.0 * (x * x + y * y),
            ],
        ])
    }
}

/// Applies `world = R·local + t`.
#[inline]
fn apply(r: &[[f64; 3]; 3], t: &[f64; 3], p: [f64; 3]) -> [f64; 3] {
    [
        r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2] + t[0],
        r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2] + t[1],
        r[2][0] * p[0] + r[2][1] * p[1] + r[2][2] * p[2] + t[2],
    ]
}

/// One scan for [`write()`] (and for the PTX writer, which shares it).
#[derive(Debug, Clone)]
pub struct WriterScan<P> {
    /// The points, metres, in the scanner's local frame when `pose` is set (readers apply the
    /// pose to get world coordinates), otherwise in the world frame.
    pub points: P,
    /// Scanner pose (local → world); `None` writes no pose (identity).
    pub pose: Option<Pose>,
    /// Acquisition start of the scan (E57 only; PTX has no place for it).
    pub acquired_at: Option<DateTime<Utc>>,
}

impl<P> WriterScan<P> {
    /// Scanner-local points with an optional pose, no acquisition time.
    pub fn local(points: P, pose: Option<Pose>) -> Self {
        Self {
            points,
            pose,
            acquired_at: None,
        }
    }
}

impl<I: Iterator<Item = [f64; 3]>> WriterScan<WorldToLocal<I>> {
    /// World points of a scanner standing at `origin_m` (world, metres, axes unrotated): they
    /// are stored relative to the origin with a translation pose, so a reader gets the same
    /// world points back and the origin as the scan's scanner position.
    pub fn from_world<P: IntoIterator<IntoIter = I>>(points_world: P, origin_m: [f64; 3]) -> Self {
        Self {
            points: WorldToLocal {
                inner: points_world.into_iter(),
                origin_m,
            },
            pose: Some(Pose::at(origin_m)),
            acquired_at: None,
        }
    }
}

/// Iterator adapter of [`WriterScan::from_world`]: world points minus the scanner origin.
#[derive(Debug, Clone)]
pub struct WorldToLocal<I> {
    inner: I,
    origin_m: [f64; 3],
}

impl<I: Iterator<Item = [f64; 3]>> Iterator for WorldToLocal<I> {
    type Item = [f64; 3];

    fn next(&mut self) -> Option<[f64; 3]> {
        let o = self.origin_m;
        self.inner
            .next()
            .map(|p| [p[0] - o[0], p[1] - o[1], p[2] - o[2]])
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        self.inner.size_hint()
    }
}

/// The path a writer fills before renaming it to `path`, so that a half-written file never
/// carries the final name (a drop folder ignores `.part` files).
pub(crate) fn part_path(path: &Path) -> PathBuf {
    let mut name = path
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(".part");
    path.with_file_name(name)
}

/// Writes `scans` to a new E57 file at `path`, one `data3D` entry per scan, coordinates as
/// double-precision Cartesian values (exact round trip), each scan's pose and acquisition time
/// when given. Points are streamed to the file packet by packet.
///
/// The file is written as `path` + `.part` and renamed when complete; on error the part file is
/// removed. Returns the number of points written. Non-finite coordinates or poses are errors.
///
/// A simulator with world points and a scanner position:
/// ```no_run
/// use damwatch::cloud::e57::{self, WriterScan};
/// let world = vec![[10.0, 0.0, 1.0], [10.0, 0.5, 1.2]];
/// let origin = [0.0, 0.0, 1.5];
/// e57::write(std::path::Path::new("epoch.e57"), [WriterScan::from_world(world, origin)])?;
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

fn write_part<S, P>(path: &Path, part: &Path, scans: S) -> Result<u64, CloudError>
where
    S: IntoIterator<Item = WriterScan<P>>,
    P: IntoIterator<Item = [f64; 3]>,
{
    let werr = |what: &str, e: e57::Error| CloudError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(format!("writing E57 {what}: {e}")),
    };
    let mut writer =
        e57::E57Writer::from_file(part, &guid()).map_err(|e| werr("file header", e))?;
    let mut total = 0u64;
    for (k, scan) in scans.into_iter().enumerate() {
        let prototype = vec![
            Record::CARTESIAN_X_F64,
            Record::CARTESIAN_Y_F64,
            Record::CARTESIAN_Z_F64,
        ];
        let mut pc = writer
            .add_pointcloud(&guid(), prototype)
            .map_err(|e| werr("scan", e))?;
        pc.set_name(Some(format!("scan {k}")));
        if let Some(pose) = scan.pose {
            if pose.rotation_matrix().is_none() {
                return Err(CloudError::invalid(
                    path,
                    Format::E57,
                    format!(
                        "writing scan {k}: the pose is not finite or its quaternion is zero: {pose:?}"
                    ),
                ));
            }
            let [w, x, y, z] = pose.rotation;
            let n = (w * w + x * x + y * y + z * z).sqrt();
            pc.set_transform(Some(e57::Transform {
                rotation: e57::Quaternion {
                    w: w / n,
                    x: x / n,
                    y: y / n,
                    z: z / n,
                },
                translation: e57::Translation {
                    x: pose.translation_m[0],
                    y: pose.translation_m[1],
                    z: pose.translation_m[2],
                },
            }));
        }
        if let Some(t) = scan.acquired_at {
            pc.set_acquisition_start(Some(e57::DateTime {
                gps_time: utc_to_gps_seconds(t),
                atomic_reference: false,
            }));
        }
        for p in scan.points {
            check_finite(path, total, p)?;
            pc.add_point(vec![
                RecordValue::Double(p[0]),
                RecordValue::Double(p[1]),
                RecordValue::Double(p[2]),
            ])
            .map_err(|e| werr("point", e))?;
            total += 1;
        }
        pc.finalize().map_err(|e| werr("scan", e))?;
    }
    writer.finalize().map_err(|e| werr("XML section", e))?;
    drop(writer);
    // On disk before the rename makes it visible under its final name.
    File::open(part)
        .and_then(|f| f.sync_all())
        .map_err(|e| CloudError::io(path, e))?;
    Ok(total)
}

/// A random GUID in the usual textual form (E57 requires one per file and per scan).
fn guid() -> String {
    let v: u128 = rand::random();
    let h = format!("{v:032x}");
    format!(
        "{{{}-{}-{}-{}-{}}}",
        &h[0..8],
        &h[8..12],
        &h[12..16],
        &h[16..20],
        &h[20..32]
    )
}

/// Reads and checks the 48-byte header against the real file size (see the module docs).
/// Returns the file's size in bytes.
fn check_header(path: &Path, file: &mut File) -> Result<u64, CloudError> {
    let bad = |reason: String| CloudError::invalid(path, Format::E57, reason);
    let len = file
        .seek(SeekFrom::End(0))
        .map_err(|e| CloudError::io(path, e))?;
    if len < HEADER_BYTES as u64 {
        return Err(bad(format!(
            "the file has {len} bytes, fewer than the {HEADER_BYTES}-byte E57 header"
        )));
    }
    let mut h = [0u8; HEADER_BYTES];
    file.seek(SeekFrom::Start(0))
        .and_then(|_| file.read_exact(&mut h))
        .map_err(|e| CloudError::io(path, e))?;
    let u32_at = |o: usize| u32::from_le_bytes([h[o], h[o + 1], h[o + 2], h[o + 3]]);
    let u64_at = |o: usize| {
        let mut b = [0u8; 8];
        b.copy_from_slice(&h[o..o + 8]);
        u64::from_le_bytes(b)
    };
    if &h[0..8] != b"ASTM-E57" {
        return Err(bad(format!(
            "wrong signature {:?}, expected \"ASTM-E57\"",
            String::from_utf8_lossy(&h[0..8])
        )));
    }
    let (major, minor) = (u32_at(8), u32_at(12));
    if (major, minor) != (1, 0) {
        return Err(bad(format!(
            "unsupported format version {major}.{minor}, only 1.0 exists"
        )));
    }
    let phys_len = u64_at(16);
    let xml_offset = u64_at(24);
    let xml_len = u64_at(32);
    let page = u64_at(40);
    if page != PAGE_BYTES {
        return Err(bad(format!(
            "unsupported page size {page} bytes, expected {PAGE_BYTES}"
        )));
    }
    if phys_len != len {
        return Err(bad(format!(
            "the header says the file has {phys_len} bytes, but it has {len} (truncated or padded)"
        )));
    }
    if len % PAGE_BYTES != 0 {
        return Err(bad(format!(
            "the file size {len} is not a whole number of {PAGE_BYTES}-byte pages (truncated)"
        )));
    }
    if xml_offset < HEADER_BYTES as u64
        || xml_offset >= len
        || xml_offset % PAGE_BYTES >= PAGE_PAYLOAD_BYTES
    {
        return Err(bad(format!(
            "the XML section offset {xml_offset} is outside the file's {len} bytes of data"
        )));
    }
    // Payload bytes from the XML offset to the end of the file: whole pages carry 1020 bytes.
    let logical_end = len / PAGE_BYTES * PAGE_PAYLOAD_BYTES;
    let logical_start = xml_offset / PAGE_BYTES * PAGE_PAYLOAD_BYTES + xml_offset % PAGE_BYTES;
    let available = logical_end - logical_start;
    if xml_len == 0 || xml_len > available {
        return Err(bad(format!(
            "the header claims an XML section of {xml_len} bytes at offset {xml_offset}, but only {available} bytes follow it"
        )));
    }
    if xml_len > MAX_XML_BYTES {
        return Err(bad(format!(
            "the XML section of {xml_len} bytes is larger than the {MAX_XML_BYTES} bytes supported"
        )));
    }
    check_xml_shape(path, file, logical_start, xml_len)?;
    // The crate reads the header again from the current position.
    file.seek(SeekFrom::Start(0))
        .map_err(|e| CloudError::io(path, e))?;
    Ok(len)
}

/// Physical file offset of a logical (checksum-free) offset.
fn physical(logical: u64) -> u64 {
    logical / PAGE_PAYLOAD_BYTES * PAGE_BYTES + logical % PAGE_PAYLOAD_BYTES
}

/// Logical offset of a physical one, or `None` when it points into a page checksum.
fn logical(physical: u64) -> Option<u64> {
    let in_page = physical % PAGE_BYTES;
    (in_page < PAGE_PAYLOAD_BYTES).then(|| physical / PAGE_BYTES * PAGE_PAYLOAD_BYTES + in_page)
}

/// Fills `buf` with the logical bytes from logical offset `start`, skipping page checksums.
/// The checksums are not verified here: the crate verifies them when it reads the same pages.
fn read_logical(file: &mut File, start: u64, buf: &mut [u8]) -> std::io::Result<()> {
    let mut pos = start;
    let mut filled = 0;
    while filled < buf.len() {
        let in_page = (pos % PAGE_PAYLOAD_BYTES) as usize;
        let n = (PAGE_PAYLOAD_BYTES as usize - in_page).min(buf.len() - filled);
        file.seek(SeekFrom::Start(physical(pos)))?;
        file.read_exact(&mut buf[filled..filled + n])?;
        filled += n;
        pos += n as u64;
    }
    Ok(())
}

/// Scans the XML section (`len` logical bytes from logical offset `start`) for the shapes the
/// XML parser handles badly (see [`XmlShape`]) before the crate parses it.
fn check_xml_shape(path: &Path, file: &mut File, start: u64, len: u64) -> Result<(), CloudError> {
    let mut shape = XmlShape::default();
    let mut buf = vec![0u8; XML_SCAN_BYTES];
    let mut done = 0u64;
    while done < len {
        let n = (len - done).min(XML_SCAN_BYTES as u64) as usize;
        read_logical(file, start + done, &mut buf[..n]).map_err(|e| CloudError::io(path, e))?;
        shape.feed(&buf[..n]).map_err(|(at, why)| {
            CloudError::invalid(
                path,
                Format::E57,
                format!("the XML section {why} (at byte {})", done + at as u64),
            )
        })?;
        done += n as u64;
    }
    Ok(())
}

/// Where [`XmlShape`] is in the markup.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
enum XmlState {
    /// Character data between tags.
    #[default]
    Text,
    /// Just after `<`.
    Open,
    /// Just after `<!`.
    Bang,
    /// Inside a start tag (`end == false`) or an end tag, outside attribute values.
    Tag { end: bool },
    /// Inside an attribute value of a start tag, quoted with `quote`.
    Value { quote: u8 },
    /// Inside `<!-- … -->`.
    Comment,
    /// Inside `<![CDATA[ … ]]>`.
    CData,
    /// Inside `<? … ?>` (the XML declaration or a processing instruction).
    Pi,
}

/// A byte scan of XML that counts namespace declarations and tracks element depth, stopping at
/// the first that exceeds [`MAX_XML_NAMESPACES`] or [`MAX_XML_DEPTH`].
///
/// It errs on the side of counting: every `xmlns` inside a tag outside quotes counts (also as
/// part of a longer name), and markup that could hide elements from the scan is refused rather
/// than skipped: a document type declaration (E57 has none) can define entities that expand to
/// elements. Comments, CDATA sections and processing instructions are skipped up to their first
/// terminator, where XML ends them too.
#[derive(Debug, Default)]
struct XmlShape {
    state: XmlState,
    depth: u32,
    namespaces: u32,
    /// Bytes of `xmlns` matched so far at the current position of a tag.
    matched: usize,
    /// The two bytes before the current one in the current markup (for `/>`, `-->`, `]]>`, `?>`).
    prev: u8,
    prev2: u8,
}

impl XmlShape {
    /// Scans the next bytes. On error, returns the index in `bytes` and the reason.
    fn feed(&mut self, bytes: &[u8]) -> Result<(), (usize, String)> {
        for (i, &b) in bytes.iter().enumerate() {
            let ended = |s: &Self, last: u8| b == b'>' && s.prev == last && s.prev2 == last;
            let next = match self.state {
                XmlState::Text => {
                    if b == b'<' {
                        XmlState::Open
                    } else {
                        XmlState::Text
                    }
                }
                XmlState::Open => match b {
                    b'!' => XmlState::Bang,
                    b'?' => XmlState::Pi,
                    b'/' => XmlState::Tag { end: true },
                    _ => {
                        self.matched = 0;
                        self.tag_byte(b, false, i)?
                    }
                },
                XmlState::Bang => match b {
                    b'-' => XmlState::Comment,
                    b'[' => XmlState::CData,
                    _ => {
                        return Err((
                            i,
                            "has a document type or other declaration (`<!`), which E57 does not use"
                                .into(),
                        ));
                    }
                },
                XmlState::Tag { end } => self.tag_byte(b, end, i)?,
                XmlState::Value { quote } => {
                    if b == quote {
                        XmlState::Tag { end: false }
                    } else {
                        XmlState::Value { quote }
                    }
                }
                XmlState::Comment if ended(self, b'-') => XmlState::Text,
                XmlState::CData if ended(self, b']') => XmlState::Text,
                XmlState::Pi if b == b'>' && self.prev == b'?' => XmlState::Text,
                s @ (XmlState::Comment | XmlState::CData | XmlState::Pi) => s,
            };
            if next != self.state {
                // Terminators are matched within one construct only.
                self.prev = 0;
                self.prev2 = 0;
            } else {
                self.prev2 = self.prev;
                self.prev = b;
            }
            self.state = next;
        }
        Ok(())
    }

    /// One byte of a tag outside quotes: counts `xmlns`, follows quotes, and at `>` updates
    /// the depth. Returns the next state.
    fn tag_byte(&mut self, b: u8, end: bool, i: usize) -> Result<XmlState, (usize, String)> {
        const XMLNS: &[u8] = b"xmlns";
        if b == XMLNS[self.matched] {
            self.matched += 1;
            if self.matched == XMLNS.len() {
                self.matched = 0;
                self.namespaces += 1;
                if self.namespaces > MAX_XML_NAMESPACES {
                    return Err((
                        i,
                        format!(
                            "declares more than {MAX_XML_NAMESPACES} namespaces (xmlns attributes); E57 files declare a handful"
                        ),
                    ));
                }
            }
        } else {
            // `x` does not occur again in `xmlns`, so a mismatch restarts at 0 or 1.
            self.matched = usize::from(b == XMLNS[0]);
        }
        Ok(match b {
            b'"' | b'\'' if !end => XmlState::Value { quote: b },
            b'>' if end => {
                self.depth = self.depth.saturating_sub(1);
                XmlState::Text
            }
            b'>' => {
                if self.prev != b'/' {
                    self.depth += 1;
                    if self.depth > MAX_XML_DEPTH {
                        return Err((
                            i,
                            format!(
                                "nests elements more than {MAX_XML_DEPTH} levels deep; E57 files nest about 10"
                            ),
                        ));
                    }
                }
                XmlState::Text
            }
            _ => XmlState::Tag { end },
        })
    }
}

/// Bits a record of this type takes in a data packet (E57 §9: integers use the fewest bits
/// that hold `max − min`; a field with `min == max` takes none).
fn record_bits(dt: &RecordDataType) -> u64 {
    let int_bits = |min: i64, max: i64| {
        let range = i128::from(max) - i128::from(min);
        if range > 0 {
            u64::from(range.ilog2()) + 1
        } else {
            0
        }
    };
    match dt {
        RecordDataType::Single { .. } => 32,
        RecordDataType::Double { .. } => 64,
        RecordDataType::ScaledInteger { min, max, .. } => int_bits(*min, *max),
        RecordDataType::Integer { min, max } => int_bits(*min, *max),
    }
}

/// What the worker needs to know about one scan.
#[derive(Debug, Clone)]
struct ScanPlan {
    records: u64,
    /// Local → world rotation, row-major.
    rotation: [[f64; 3]; 3],
    /// Local → world translation, metres.
    translation: [f64; 3],
    /// Bits one record takes in the data packets (sum of the prototype's bits).
    record_bits: u64,
    /// The same in bytes.
    record_bytes: f64,
}

/// Checks the binary section of every scan with records: its header lies in the file, the
/// section (as long as its header says) ends inside the file, its data starts inside it, and no
/// two scans' sections overlap. Scans sharing one section would deliver its points once per
/// scan, each within the file-size check on its own.
fn check_sections(
    path: &Path,
    file: &mut File,
    pcs: &[PointCloud],
    plans: &[ScanPlan],
    logical_len: u64,
) -> Result<(), CloudError> {
    let header_bytes = 32u64;
    // (logical start, logical end, scan index)
    let mut ranges: Vec<(u64, u64, usize)> = Vec::with_capacity(pcs.len());
    for (k, (pc, plan)) in pcs.iter().zip(plans).enumerate() {
        if plan.records == 0 {
            continue;
        }
        let bad =
            |reason: String| CloudError::invalid(path, Format::E57, format!("scan {k}: {reason}"));
        let start = logical(pc.file_offset)
            .filter(|s| s.saturating_add(header_bytes) <= logical_len)
            .ok_or_else(|| {
                bad(format!(
                    "the binary section offset {} is not inside the file's data",
                    pc.file_offset
                ))
            })?;
        let mut h = [0u8; 32];
        read_logical(file, start, &mut h).map_err(|e| CloudError::io(path, e))?;
        let u64_at = |o: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&h[o..o + 8]);
            u64::from_le_bytes(b)
        };
        if h[0] != 1 {
            return Err(bad(format!(
                "the binary section at offset {} is not a compressed vector section (id {})",
                pc.file_offset, h[0]
            )));
        }
        let section_len = u64_at(8);
        let data_offset = u64_at(16);
        let end = start
            .checked_add(section_len)
            .filter(|e| *e <= logical_len)
            .ok_or_else(|| {
                bad(format!(
                    "the binary section at offset {} claims {section_len} bytes, more than the file's data after it",
                    pc.file_offset
                ))
            })?;
        let inside = logical(data_offset).is_some_and(|d| d >= start + header_bytes && d < end);
        if !inside {
            return Err(bad(format!(
                "the point data offset {data_offset} is outside its binary section at offset {} ({section_len} bytes)",
                pc.file_offset
            )));
        }
        ranges.push((start, end, k));
    }
    ranges.sort_unstable();
    for w in ranges.windows(2) {
        let ((_, a_end, a), (b_start, _, b)) = (w[0], w[1]);
        if b_start < a_end {
            let (a, b) = (a.min(b), a.max(b));
            return Err(CloudError::invalid(
                path,
                Format::E57,
                format!(
                    "scans {a} and {b} share binary data: their sections overlap (each scan needs its own)"
                ),
            ));
        }
    }
    Ok(())
}

/// Checks one scan descriptor and turns it into a plan and its [`ScanInfo`].
fn plan_scan(
    path: &Path,
    k: usize,
    pc: &PointCloud,
    logical_len: u64,
) -> Result<(ScanPlan, ScanInfo), CloudError> {
    let bad =
        |reason: String| CloudError::invalid(path, Format::E57, format!("scan {k}: {reason}"));
    let has = |n: RecordName| pc.prototype.iter().any(|r| r.name == n);
    let cartesian =
        has(RecordName::CartesianX) && has(RecordName::CartesianY) && has(RecordName::CartesianZ);
    let spherical = has(RecordName::SphericalRange)
        && has(RecordName::SphericalAzimuth)
        && has(RecordName::SphericalElevation);
    let bits: u64 = pc.prototype.iter().map(|r| record_bits(&r.data_type)).sum();
    if pc.records > 0 {
        if !cartesian && !spherical {
            return Err(bad(
                "the prototype has neither Cartesian (cartesianX/Y/Z) nor spherical (sphericalRange/Azimuth/Elevation) coordinates".into(),
            ));
        }
        if bits == 0 {
            return Err(bad(format!(
                "all {} prototype fields are constant (zero bits per record), which cannot be decoded",
                pc.prototype.len()
            )));
        }
        let need_bits = u128::from(pc.records) * u128::from(bits);
        let have_bits = u128::from(logical_len) * 8;
        if need_bits > have_bits {
            return Err(bad(format!(
                "declares {} records of {bits} bits each ({} bytes), more than the file's {logical_len} bytes of data",
                pc.records,
                need_bits.div_ceil(8)
            )));
        }
    }
    let pose = match &pc.transform {
        Some(t) => Pose {
            rotation: [t.rotation.w, t.rotation.x, t.rotation.y, t.rotation.z],
            translation_m: [t.translation.x, t.translation.y, t.translation.z],
        },
        None => Pose::identity(),
    };
    let rotation = pose.rotation_matrix().ok_or_else(|| {
        bad(format!(
            "the pose is not finite or its quaternion is zero: {pose:?}"
        ))
    })?;
    // The pose's translation is where the local frame's origin lies in the world. With a pose,
    // that is the scanner (E57 §8.4: data3D local coordinates are the sensor's). Without one,
    // only spherical coordinates prove that the local origin is the sensor; Cartesian files
    // without a pose are often already merged into a project frame, so no origin is claimed.
    let origin = (pc.transform.is_some() || spherical).then_some(pose.translation_m);
    Ok((
        ScanPlan {
            records: pc.records,
            rotation,
            translation: pose.translation_m,
            record_bits: bits,
            record_bytes: bits as f64 / 8.0,
        },
        ScanInfo {
            points: Some(pc.records),
            origin,
        },
    ))
}

/// A [`File`] that counts the bytes handed to the crate (the memory guard in the module docs).
struct CountingFile {
    file: File,
    read: Rc<Cell<u64>>,
}

impl Read for CountingFile {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.file.read(buf)?;
        self.read.set(self.read.get() + n as u64);
        Ok(n)
    }
}

impl Seek for CountingFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.file.seek(pos)
    }
}

type CrateReader = e57::E57Reader<CountingFile>;

/// An opened file, as the worker holds it.
struct Opened {
    reader: CrateReader,
    pcs: Vec<PointCloud>,
    plans: Vec<ScanPlan>,
    info: SourceInfo,
    /// Bytes the crate has read from the file so far.
    read: Rc<Cell<u64>>,
}

/// Opens the file in the worker thread: header check, XML, scan plans.
fn open_worker(path: &Path) -> Result<Opened, CloudError> {
    let mut file = File::open(path).map_err(|e| CloudError::io(path, e))?;
    let len = check_header(path, &mut file)?;
    // A second handle for the section headers, read before any point. It shares the position
    // with the crate's, which seeks before every page it reads.
    let mut probe = file.try_clone().map_err(|e| CloudError::io(path, e))?;
    let read = Rc::new(Cell::new(0));
    let counting = CountingFile {
        file,
        read: Rc::clone(&read),
    };
    let reader = e57::E57Reader::new(counting).map_err(|e| {
        CloudError::invalid(
            path,
            Format::E57,
            format!("reading the header and XML: {e}"),
        )
    })?;
    let pcs = reader.pointclouds();
    let logical_len = len / PAGE_BYTES * PAGE_PAYLOAD_BYTES;
    let mut plans = Vec::with_capacity(pcs.len());
    let mut scans = Vec::with_capacity(pcs.len());
    for (k, pc) in pcs.iter().enumerate() {
        let (plan, info) = plan_scan(path, k, pc, logical_len)?;
        plans.push(plan);
        scans.push(info);
    }
    let need_bits: u128 = plans
        .iter()
        .map(|p| u128::from(p.records) * u128::from(p.record_bits))
        .sum();
    if need_bits > u128::from(logical_len) * 8 {
        let declared: u128 = plans.iter().map(|p| u128::from(p.records)).sum();
        return Err(CloudError::invalid(
            path,
            Format::E57,
            format!(
                "the {} scans together declare {declared} records ({} bytes), more than the file's {logical_len} bytes of data",
                plans.len(),
                need_bits.div_ceil(8)
            ),
        ));
    }
    check_sections(path, &mut probe, &pcs, &plans, logical_len)?;
    let declared: u128 = plans.iter().map(|p| u128::from(p.records)).sum();
    let acquired_at = pcs
        .iter()
        .find_map(|pc| pc.acquisition_start.as_ref())
        .and_then(|t| gps_seconds_to_utc(t.gps_time));
    let info = SourceInfo {
        path: path.to_path_buf(),
        format: Format::E57,
        // All scans' records together fit in the file's bits (checked above), so their sum
        // fits in a u64 as well.
        declared_points: Some(u64::try_from(declared).unwrap_or(u64::MAX)),
        scans,
        acquired_at,
    };
    Ok(Opened {
        reader,
        pcs,
        plans,
        info,
        read,
    })
}

/// A request from the caller: fill this buffer with at most this many points.
struct Request {
    buf: Vec<[f64; 3]>,
    max: usize,
}

/// The worker's answer: the filled buffer, the scan it came from, and whether the file is done.
struct Filled {
    buf: Vec<[f64; 3]>,
    scan: usize,
    done: bool,
}

type Response = Result<Filled, CloudError>;

/// The worker thread: opens the file, reports its info, then answers requests until the file is
/// exhausted, an error occurs, or the caller hangs up.
fn worker(
    path: PathBuf,
    info_tx: SyncSender<Result<SourceInfo, CloudError>>,
    requests: Receiver<Request>,
    responses: SyncSender<Response>,
) {
    let Opened {
        mut reader,
        pcs,
        plans,
        info,
        read,
    } = match open_worker(&path) {
        Ok(v) => v,
        Err(e) => {
            let _ = info_tx.send(Err(e));
            return;
        }
    };
    if info_tx.send(Ok(info)).is_err() {
        return;
    }
    let mut pending: Option<Request> = None;
    let mut index_base = 0u64;
    for (k, (pc, plan)) in pcs.iter().zip(&plans).enumerate() {
        if plan.records == 0 {
            continue;
        }
        let mut it = match reader.pointcloud_simple(pc) {
            Ok(it) => it,
            Err(e) => {
                let err = CloudError::invalid(
                    &path,
                    Format::E57,
                    format!("scan {k}: opening the point data: {e}"),
                );
                answer_with_error(pending.take(), &requests, &responses, err);
                return;
            }
        };
        // Pose and conversions are done here; the crate's normalisations are not needed.
        it.apply_pose(false);
        it.spherical_to_cartesian(true);
        it.intensity_to_color(false);
        it.normalize_color(false);
        it.normalize_intensity(false);
        let bytes0 = read.get();
        let mut consumed = 0u64;
        loop {
            let req = match pending.take() {
                Some(r) => r,
                None => match requests.recv() {
                    Ok(r) => r,
                    Err(_) => return,
                },
            };
            let mut buf = req.buf;
            buf.clear();
            let max = req.max.max(1);
            let step = fill(
                &path,
                k,
                plan,
                &mut it,
                &mut buf,
                max,
                &mut consumed,
                index_base,
                &read,
                bytes0,
            );
            match step {
                Err(e) => {
                    let _ = responses.send(Err(e));
                    return;
                }
                Ok(exhausted) => {
                    if buf.is_empty() && exhausted {
                        // Every remaining point of this scan was invalid: serve the same
                        // request from the next scan.
                        pending = Some(Request { buf, max: req.max });
                        break;
                    }
                    if responses
                        .send(Ok(Filled {
                            buf,
                            scan: k,
                            done: false,
                        }))
                        .is_err()
                    {
                        return;
                    }
                    if exhausted {
                        break;
                    }
                }
            }
        }
        index_base += plan.records;
    }
    // End of file: answer every further request with an empty, final chunk.
    loop {
        let req = match pending.take() {
            Some(r) => r,
            None => match requests.recv() {
                Ok(r) => r,
                Err(_) => return,
            },
        };
        let mut buf = req.buf;
        buf.clear();
        if responses
            .send(Ok(Filled {
                buf,
                scan: 0,
                done: true,
            }))
            .is_err()
        {
            return;
        }
    }
}

fn answer_with_error(
    pending: Option<Request>,
    requests: &Receiver<Request>,
    responses: &SyncSender<Response>,
    err: CloudError,
) {
    if pending.is_some() || requests.recv().is_ok() {
        let _ = responses.send(Err(err));
    }
}

/// Moves points from the crate's iterator into `buf` until it holds `max` or the scan ends.
/// Returns whether the scan is exhausted.
#[allow(clippy::too_many_arguments)]
fn fill<R: Read + Seek>(
    path: &Path,
    k: usize,
    plan: &ScanPlan,
    it: &mut e57::PointCloudReaderSimple<'_, R>,
    buf: &mut Vec<[f64; 3]>,
    max: usize,
    consumed: &mut u64,
    index_base: u64,
    read: &Rc<Cell<u64>>,
    bytes0: u64,
) -> Result<bool, CloudError> {
    while buf.len() < max {
        if *consumed >= plan.records {
            return Ok(true);
        }
        let point = match it.next() {
            None => return Ok(true),
            Some(Err(e)) => {
                return Err(CloudError::invalid(
                    path,
                    Format::E57,
                    format!("scan {k}, record {}: {e}", *consumed),
                ));
            }
            Some(Ok(p)) => p,
        };
        *consumed += 1;
        let pulled = (read.get() - bytes0) as f64;
        let allowed =
            *consumed as f64 * plan.record_bytes * READ_OVERHEAD_FACTOR + READ_AHEAD_SLACK_BYTES;
        if pulled > allowed {
            return Err(CloudError::invalid(
                path,
                Format::E57,
                format!(
                    "scan {k}: {pulled} bytes of point data read for {} records of {} bytes: the data packets are unbalanced (corrupt or crafted file)",
                    *consumed, plan.record_bytes
                ),
            ));
        }
        // Cartesian is valid when cartesianInvalidState is 0 (or absent), or when the crate
        // converted a valid spherical coordinate (sphericalInvalidState 0). Directions only
        // (state 1) and invalid points (state 2) have no position and are skipped.
        if let CartesianCoordinate::Valid { x, y, z } = point.cartesian {
            let p = apply(&plan.rotation, &plan.translation, [x, y, z]);
            check_finite(path, index_base + *consumed - 1, p)?;
            buf.push(p);
        }
    }
    Ok(*consumed >= plan.records)
}

/// Streaming E57 reader: see the module docs.
#[derive(Debug)]
pub struct E57Source {
    info: SourceInfo,
    requests: Option<SyncSender<Request>>,
    responses: Receiver<Response>,
    worker: Option<JoinHandle<()>>,
    /// Set once the end was reached (`Some(false)`) or an error was returned (`Some(true)`).
    finished: Option<bool>,
}

impl E57Source {
    /// Opens the file, checks its header and scan descriptors, and starts the worker that
    /// decodes the points (see the module docs).
    pub fn open(path: &Path) -> Result<Self, CloudError> {
        let (info_tx, info_rx) = sync_channel(1);
        let (req_tx, req_rx) = sync_channel(1);
        let (resp_tx, resp_rx) = sync_channel(1);
        let owned = path.to_path_buf();
        let handle = std::thread::Builder::new()
            .name("e57-reader".into())
            .spawn(move || worker(owned, info_tx, req_rx, resp_tx))
            .map_err(|e| CloudError::io(path, e))?;
        match info_rx.recv() {
            Ok(Ok(info)) => Ok(Self {
                info,
                requests: Some(req_tx),
                responses: resp_rx,
                worker: Some(handle),
                finished: None,
            }),
            Ok(Err(e)) => {
                let _ = handle.join();
                Err(e)
            }
            Err(_) => {
                let _ = handle.join();
                Err(CloudError::invalid(
                    path,
                    Format::E57,
                    "the E57 decoder stopped unexpectedly while reading the header and XML",
                ))
            }
        }
    }
}

impl PointSource for E57Source {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn next_chunk(
        &mut self,
        chunk: &mut PointChunk,
        max_points: usize,
    ) -> Result<bool, CloudError> {
        chunk.xyz.clear();
        match self.finished {
            Some(false) => return Ok(false),
            Some(true) => {
                return Err(CloudError::invalid(
                    &self.info.path,
                    Format::E57,
                    "reading stopped after an earlier error",
                ));
            }
            None => {}
        }
        let stopped = || {
            CloudError::invalid(
                &self.info.path,
                Format::E57,
                "the E57 decoder stopped unexpectedly while reading points",
            )
        };
        let Some(requests) = &self.requests else {
            return Err(stopped());
        };
        let request = Request {
            buf: std::mem::take(&mut chunk.xyz),
            max: max_points,
        };
        if requests.send(request).is_err() {
            self.finished = Some(true);
            return Err(stopped());
        }
        match self.responses.recv() {
            Ok(Ok(filled)) => {
                chunk.xyz = filled.buf;
                chunk.scan = filled.scan;
                if filled.done {
                    self.finished = Some(false);
                    Ok(false)
                } else {
                    Ok(true)
                }
            }
            Ok(Err(e)) => {
                self.finished = Some(true);
                Err(e)
            }
            Err(_) => {
                self.finished = Some(true);
                Err(stopped())
            }
        }
    }
}

impl Drop for E57Source {
    fn drop(&mut self) {
        // Hanging up makes the worker's next `recv` fail, so it returns; it is never blocked on
        // a send because every request gets exactly one answer and the channel holds one.
        self.requests = None;
        if let Some(h) = self.worker.take() {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn leap_second_table_matches_calendar_dates() {
        let dates = [
            (1981, 7),
            (1982, 7),
            (1983, 7),
            (1985, 7),
            (1988, 1),
            (1990, 1),
            (1991, 1),
            (1992, 7),
            (1993, 7),
            (1994, 7),
            (1996, 1),
            (1997, 7),
            (1999, 1),
            (2006, 1),
            (2009, 1),
            (2012, 7),
            (2015, 7),
            (2017, 1),
        ];
        for (i, (y, m)) in dates.iter().enumerate() {
            let t = Utc.with_ymd_and_hms(*y, *m, 1, 0, 0, 0).single().unwrap();
            assert_eq!(LEAP_SECONDS[i], (t.timestamp(), i as i64 + 1));
        }
        let epoch = Utc.with_ymd_and_hms(1980, 1, 6, 0, 0, 0).single().unwrap();
        assert_eq!(epoch.timestamp(), GPS_EPOCH_UNIX_S);
    }

    #[test]
    fn quaternion_of_90_degrees_about_z_turns_x_into_y() {
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let r = Pose {
            rotation: [h, 0.0, 0.0, h],
            translation_m: [0.0; 3],
        }
        .rotation_matrix()
        .unwrap();
        let p = apply(&r, &[0.0; 3], [1.0, 0.0, 0.0]);
        // Rounding of cos/sin 45° in f64: a few ulp of 1.
        assert!((p[0]).abs() < 1e-15 && (p[1] - 1.0).abs() < 1e-15 && p[2].abs() < 1e-15);
    }
}
