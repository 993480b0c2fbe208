//! Stanford PLY points (reader and writer).
//!
//! In: a PLY file in `ascii`, `binary_little_endian` or `binary_big_endian` encoding. The
//! `vertex` element must have scalar `x`, `y` and `z` properties of any numeric type (float and
//! double in practice), in any order among other properties; other vertex properties (normals,
//! colours, lists) and other elements (faces, edges, before or after the vertices) are skipped.
//! Out: a [`PointSource`] yielding the vertices in file order, one scan, no origin.
//!
//! The header is parsed by hand and the records are streamed: nothing holds the whole file. The
//! element counts are checked against the file size before any data is read (every record needs
//! at least its fixed-size properties' bytes, or two characters per value in ASCII), so a lying
//! count is an error up front, and a truncated list later is an error at the record.

use std::fs::File;
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use super::ascii::{
    LineShape, MAX_LINE_BYTES, TextBlocks, WRITE_BUFFER_BYTES, WriteError, last_token,
    parse_number, show, tokens, trim,
};
use super::{CloudError, Format, PointChunk, PointSource, ScanInfo, SourceInfo, check_finite};

/// Largest header accepted, bytes. Real headers are a few hundred bytes; the cap bounds what a
/// file without `end_header` makes us read.
const MAX_HEADER_BYTES: u64 = 1 << 20;

/// Binary read buffer, bytes.
const BINARY_BUFFER_BYTES: usize = 1 << 20;

/// A scalar property type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &[u8]) -> Option<Self> {
        Some(match name {
            b"char" | b"int8" => Scalar::I8,
            b"uchar" | b"uint8" => Scalar::U8,
            b"short" | b"int16" => Scalar::I16,
            b"ushort" | b"uint16" => Scalar::U16,
            b"int" | b"int32" => Scalar::I32,
            b"uint" | b"uint32" => Scalar::U32,
            b"float" | b"float32" => Scalar::F32,
            b"double" | b"float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    /// Decodes a value from the first `size()` bytes of `b` (the caller guarantees the length).
    #[inline]
    fn decode(self, b: &[u8], big_endian: bool) -> f64 {
        macro_rules! num {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                if big_endian {
                    <$t>::from_be_bytes(a) as f64
                } else {
                    <$t>::from_le_bytes(a) as f64
                }
            }};
        }
        match self {
            Scalar::I8 => num!(i8, 1),
            Scalar::U8 => num!(u8, 1),
            Scalar::I16 => num!(i16, 2),
            Scalar::U16 => num!(u16, 2),
            Scalar::I32 => num!(i32, 4),
            Scalar::U32 => num!(u32, 4),
            Scalar::F32 => num!(f32, 4),
            Scalar::F64 => num!(f64, 8),
        }
    }
}

/// A property's type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

#[derive(Debug, Clone)]
struct Property {
    name: String,
    kind: Kind,
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: u64,
    props: Vec<Property>,
}

impl Element {
    /// Bytes of one binary record if it has no lists.
    fn fixed_size(&self) -> Option<usize> {
        self.props.iter().try_fold(0usize, |acc, p| match p.kind {
            Kind::Scalar(s) => Some(acc + s.size()),
            Kind::List { .. } => None,
        })
    }

    /// Fewest bytes one record can take.
    fn min_record_bytes(&self, encoding: Encoding) -> u64 {
        self.props
            .iter()
            .map(|p| match (encoding, p.kind) {
                // A value and a separator (or the line end).
                (Encoding::Ascii, _) => 2,
                (_, Kind::Scalar(s)) => s.size() as u64,
                (_, Kind::List { count, .. }) => count.size() as u64,
            })
            .sum()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Encoding {
    Ascii,
    LittleEndian,
    BigEndian,
}

/// The parsed header.
#[derive(Debug)]
struct Header {
    encoding: Encoding,
    elements: Vec<Element>,
    /// Bytes of the header, up to and including the `end_header` line end.
    len: u64,
    /// Lines of the header.
    lines: u64,
}

/// Streaming PLY reader.
#[derive(Debug)]
pub struct PlySource {
    info: SourceInfo,
    body: Body,
    /// The vertex element's layout.
    vertex: Element,
    /// Positions of x, y, z among the vertex properties.
    xyz_props: [usize; 3],
    /// Vertices not yet read.
    left: u64,
    next_index: u64,
    done: bool,
    /// The vertex lines read so far (ASCII), for telling a last line cut short.
    shape: LineShape,
}

#[derive(Debug)]
enum Body {
    Ascii(TextBlocks),
    Binary(BinaryReader),
}

impl PlySource {
    /// Opens the file, parses the header, checks the counts against the file size and skips the
    /// elements stored before the vertices.
    pub fn open(path: &Path) -> Result<Self, CloudError> {
        let file = File::open(path).map_err(|e| CloudError::io(path, e))?;
        let file_len = file.metadata().map_err(|e| CloudError::io(path, e))?.len();
        let header = read_header(path, file)?;
        let invalid = |why: String| CloudError::invalid(path, Format::Ply, why);
        let Some(vi) = header.elements.iter().position(|e| e.name == "vertex") else {
            return Err(invalid("the header has no vertex element".into()));
        };
        let vertex = header.elements[vi].clone();
        let mut xyz_props = [0usize; 3];
        for (k, axis) in ["x", "y", "z"].iter().enumerate() {
            match vertex.props.iter().position(|p| p.name == *axis) {
                Some(i) if matches!(vertex.props[i].kind, Kind::Scalar(_)) => xyz_props[k] = i,
                Some(_) => return Err(invalid(format!("the vertex property {axis} is a list"))),
                None => {
                    return Err(invalid(format!(
                        "the vertex element has no {axis} property"
                    )));
                }
            }
        }
        // Every element's records need at least this many bytes after the header.
        let body_len = file_len.saturating_sub(header.len);
        let need = header.elements.iter().fold(0u64, |acc, e| {
            acc.saturating_add(e.count.saturating_mul(e.min_record_bytes(header.encoding)))
        });
        // ASCII: the very last value may lack its line end.
        let slack = u64::from(header.encoding == Encoding::Ascii);
        if need.saturating_sub(slack) > body_len {
            let counts: Vec<String> = header
                .elements
                .iter()
                .map(|e| format!("{} {}", e.count, e.name))
                .collect();
            return Err(invalid(format!(
                "the header declares {} needing at least {need} bytes, but only {body_len} follow the header: truncated file or wrong count",
                counts.join(", ")
            )));
        }
        let mut body = match header.encoding {
            Encoding::Ascii => Body::Ascii(TextBlocks::open_at(
                path,
                Format::Ply,
                header.len,
                header.lines + 1,
            )?),
            Encoding::LittleEndian | Encoding::BigEndian => Body::Binary(BinaryReader::open(
                path,
                header.len,
                header.encoding == Encoding::BigEndian,
            )?),
        };
        for e in &header.elements[..vi] {
            skip_element(&mut body, e)?;
        }
        let count = vertex.count;
        Ok(Self {
            info: SourceInfo {
                path: path.to_path_buf(),
                format: Format::Ply,
                declared_points: Some(count),
                scans: vec![ScanInfo {
                    points: Some(count),
                    origin: None,
                }],
                acquired_at: None,
            },
            body,
            vertex,
            xyz_props,
            left: count,
            next_index: 0,
            done: false,
            shape: LineShape::default(),
        })
    }

    fn read_chunk(&mut self, chunk: &mut PointChunk, want: u64) -> Result<(), CloudError> {
        match &mut self.body {
            Body::Binary(r) => {
                if let Some(rec) = self.vertex.fixed_size() {
                    read_fixed(r, &self.vertex, self.xyz_props, rec, want, &mut chunk.xyz)?;
                } else {
                    for _ in 0..want {
                        chunk
                            .xyz
                            .push(read_record(r, &self.vertex, self.xyz_props)?);
                    }
                }
            }
            Body::Ascii(lines) => {
                for _ in 0..want {
                    chunk.xyz.push(read_ascii_record(
                        lines,
                        &self.vertex,
                        Some((self.xyz_props, &mut self.shape)),
                    )?);
                }
            }
        }
        let path = &self.info.path;
        for (i, p) in chunk.xyz.iter().enumerate() {
            check_finite(path, self.next_index + i as u64, *p)?;
        }
        self.next_index += want;
        self.left -= want;
        Ok(())
    }
}

impl PointSource for PlySource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    /// After an error the source is finished: later calls return `Ok(false)`.
    fn next_chunk(
        &mut self,
        chunk: &mut PointChunk,
        max_points: usize,
    ) -> Result<bool, CloudError> {
        chunk.xyz.clear();
        chunk.scan = 0;
        if self.done || self.left == 0 {
            self.done = true;
            return Ok(false);
        }
        let want = (max_points.max(1) as u64).min(self.left);
        match self.read_chunk(chunk, want) {
            Ok(()) => Ok(true),
            Err(e) => {
                self.done = true;
                chunk.xyz.clear();
                Err(e)
            }
        }
    }
}

/// Reads and parses the header from the start of `file`.
fn read_header(path: &Path, file: File) -> Result<Header, CloudError> {
    let mut reader = BufReader::new(file).take(MAX_HEADER_BYTES);
    let mut line = Vec::new();
    let mut len = 0u64;
    let mut no = 0u64;
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    let err = |no: u64, why: String| {
        CloudError::invalid(path, Format::Ply, format!("header line {no}: {why}"))
    };
    loop {
        line.clear();
        let n = (&mut reader)
            .take(MAX_LINE_BYTES as u64 + 2)
            .read_until(b'\n', &mut line)
            .map_err(|e| CloudError::io(path, e))?;
        no += 1;
        if n == 0 {
            return Err(err(
                no,
                if len >= MAX_HEADER_BYTES {
                    format!("no end_header in the first {MAX_HEADER_BYTES} bytes")
                } else {
                    "the file ends before end_header".into()
                },
            ));
        }
        len += n as u64;
        if line.last() != Some(&b'\n') {
            return Err(err(
                no,
                if n > MAX_LINE_BYTES {
                    format!("line longer than {MAX_LINE_BYTES} bytes")
                } else {
                    "the file ends before end_header".into()
                },
            ));
        }
        let text = super::ascii::strip_cr(&line[..n - 1]);
        if no == 1 {
            if text != b"ply" {
                return Err(err(no, format!("expected \"ply\", found {}", show(text))));
            }
            continue;
        }
        let words: Vec<&[u8]> = tokens(text).collect();
        match words.first().copied() {
            None => continue,
            Some(b"comment" | b"obj_info") => continue,
            Some(b"format") => {
                encoding = Some(match words.get(1..) {
                    Some([b"ascii", b"1.0"]) => Encoding::Ascii,
                    Some([b"binary_little_endian", b"1.0"]) => Encoding::LittleEndian,
                    Some([b"binary_big_endian", b"1.0"]) => Encoding::BigEndian,
                    _ => {
                        return Err(err(
                            no,
                            format!(
                                "unknown format {}: expected ascii, binary_little_endian or binary_big_endian, version 1.0",
                                show(text)
                            ),
                        ));
                    }
                });
            }
            Some(b"element") => {
                let (Some(name), Some(count), None) = (words.get(1), words.get(2), words.get(3))
                else {
                    return Err(err(
                        no,
                        format!("expected \"element NAME COUNT\", found {}", show(text)),
                    ));
                };
                let count = std::str::from_utf8(count)
                    .ok()
                    .and_then(|c| c.parse::<u64>().ok())
                    .ok_or_else(|| {
                        err(
                            no,
                            format!(
                                "element count {} is not a non-negative integer",
                                show(count)
                            ),
                        )
                    })?;
                elements.push(Element {
                    name: String::from_utf8_lossy(name).into_owned(),
                    count,
                    props: Vec::new(),
                });
            }
            Some(b"property") => {
                let Some(element) = elements.last_mut() else {
                    return Err(err(no, "property before any element".into()));
                };
                let bad_type = |t: &[u8]| err(no, format!("unknown property type {}", show(t)));
                let (kind, name) = match words.get(1..) {
                    Some([b"list", c, i, name]) => (
                        Kind::List {
                            count: Scalar::parse(c).ok_or_else(|| bad_type(c))?,
                            item: Scalar::parse(i).ok_or_else(|| bad_type(i))?,
                        },
                        name,
                    ),
                    Some([t, name]) if *t != b"list" => (
                        Kind::Scalar(Scalar::parse(t).ok_or_else(|| bad_type(t))?),
                        name,
                    ),
                    _ => {
                        return Err(err(
                            no,
                            format!(
                                "expected \"property TYPE NAME\" or \"property list COUNT_TYPE ITEM_TYPE NAME\", found {}",
                                show(text)
                            ),
                        ));
                    }
                };
                if matches!(
                    kind,
                    Kind::List {
                        count: Scalar::F32 | Scalar::F64,
                        ..
                    }
                ) {
                    return Err(err(no, "a list count must have an integer type".into()));
                }
                element.props.push(Property {
                    name: String::from_utf8_lossy(name).into_owned(),
                    kind,
                });
            }
            Some(b"end_header") => break,
            Some(other) => {
                return Err(err(no, format!("unknown header keyword {}", show(other))));
            }
        }
    }
    let Some(encoding) = encoding else {
        return Err(CloudError::invalid(
            path,
            Format::Ply,
            "the header has no format line",
        ));
    };
    Ok(Header {
        encoding,
        elements,
        len,
        lines: no,
    })
}

/// Skips all records of `e`.
fn skip_element(body: &mut Body, e: &Element) -> Result<(), CloudError> {
    match body {
        Body::Binary(r) => match e.fixed_size() {
            // The size check at open covers fixed-size elements, so this cannot overflow.
            Some(rec) => r.skip(e.count.saturating_mul(rec as u64)),
            None => {
                for _ in 0..e.count {
                    skip_record(r, e)?;
                }
                Ok(())
            }
        },
        Body::Ascii(lines) => {
            for _ in 0..e.count {
                read_ascii_record(lines, e, None)?;
            }
            Ok(())
        }
    }
}

/// Reads `want` fixed-size vertex records of `rec` bytes.
fn read_fixed(
    r: &mut BinaryReader,
    e: &Element,
    xyz_props: [usize; 3],
    rec: usize,
    want: u64,
    out: &mut Vec<[f64; 3]>,
) -> Result<(), CloudError> {
    let mut offsets = [0usize; 3];
    let mut types = [Scalar::F32; 3];
    for k in 0..3 {
        offsets[k] = e.props[..xyz_props[k]]
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(s) => s.size(),
                Kind::List { .. } => 0,
            })
            .sum();
        if let Kind::Scalar(s) = e.props[xyz_props[k]].kind {
            types[k] = s;
        }
    }
    let per_fill = (r.capacity() / rec).max(1) as u64;
    let mut left = want;
    while left > 0 {
        let n = left.min(per_fill) as usize;
        let big = r.big_endian;
        let bytes = r.take(n * rec, "vertex")?;
        out.extend(bytes.chunks_exact(rec).map(|b| {
            [
                types[0].decode(&b[offsets[0]..], big),
                types[1].decode(&b[offsets[1]..], big),
                types[2].decode(&b[offsets[2]..], big),
            ]
        }));
        left -= n as u64;
    }
    Ok(())
}

/// Reads one binary vertex record that has list properties.
fn read_record(
    r: &mut BinaryReader,
    e: &Element,
    xyz_props: [usize; 3],
) -> Result<[f64; 3], CloudError> {
    let mut p = [0.0; 3];
    for (i, prop) in e.props.iter().enumerate() {
        match prop.kind {
            Kind::Scalar(s) => {
                let big = r.big_endian;
                let v = s.decode(r.take(s.size(), &e.name)?, big);
                for k in 0..3 {
                    if xyz_props[k] == i {
                        p[k] = v;
                    }
                }
            }
            Kind::List { count, item } => skip_list(r, e, prop, count, item)?,
        }
    }
    Ok(p)
}

/// Skips one binary record of `e`.
fn skip_record(r: &mut BinaryReader, e: &Element) -> Result<(), CloudError> {
    for prop in &e.props {
        match prop.kind {
            Kind::Scalar(s) => {
                r.take(s.size(), &e.name)?;
            }
            Kind::List { count, item } => skip_list(r, e, prop, count, item)?,
        }
    }
    Ok(())
}

fn skip_list(
    r: &mut BinaryReader,
    e: &Element,
    prop: &Property,
    count: Scalar,
    item: Scalar,
) -> Result<(), CloudError> {
    let big = r.big_endian;
    let n = count.decode(r.take(count.size(), &e.name)?, big);
    if n < 0.0 {
        return Err(CloudError::invalid(
            &r.path,
            Format::Ply,
            format!("{} list {} has a negative length {n}", e.name, prop.name),
        ));
    }
    // Integer count types only (checked in the header), so `n` is an exact integer < 2^32.
    r.skip_checked((n as u64).saturating_mul(item.size() as u64), &e.name)
}

/// Reads one ASCII record (one line) of `e`; returns x, y, z if `vertex` is given, with the
/// positions of x, y and z among the properties and the vertex lines so far: a vertex line that
/// is the file's last, with no line end after it, is refused when it looks cut short (see
/// [`LineShape`]); a vertex line read is noted in it. (The records of other elements are not
/// kept, so a cut in them loses nothing.)
fn read_ascii_record(
    lines: &mut TextBlocks,
    e: &Element,
    vertex: Option<([usize; 3], &mut LineShape)>,
) -> Result<[f64; 3], CloudError> {
    let (xyz_props, mut shape) = match vertex {
        Some((xyz, shape)) => (Some(xyz), Some(shape)),
        None => (None, None),
    };
    // A list makes the lines' widths differ: a shorter last line says nothing.
    if e.props.iter().any(|p| matches!(p.kind, Kind::List { .. })) {
        shape = None;
    }
    let (no, line) = loop {
        match lines.next_line_end()? {
            None => {
                let at = lines.line;
                return Err(lines.error_at(
                    at,
                    format!(
                        "truncated: the file ends before all {} {} records",
                        e.count, e.name
                    ),
                ));
            }
            Some((no, line, ended)) if !trim(line).is_empty() => {
                let t = trim(line);
                if !ended
                    && let Some(shape) = shape.as_deref()
                    && let Some(why) = shape.cut(tokens(t).count(), last_token(t))
                {
                    return Err(lines.error_at(no, why));
                }
                break (no, line);
            }
            Some(_) => {}
        }
    };
    let mut p = [0.0; 3];
    let mut err: Option<String> = None;
    {
        let mut toks = tokens(line);
        'props: for (i, prop) in e.props.iter().enumerate() {
            match prop.kind {
                Kind::Scalar(_) => {
                    let Some(t) = toks.next() else {
                        err = Some(format!(
                            "missing value for {} (the header lists {} properties)",
                            prop.name,
                            e.props.len()
                        ));
                        break 'props;
                    };
                    if let Some(xyz) = xyz_props {
                        for k in 0..3 {
                            if xyz[k] == i {
                                match parse_number(t) {
                                    Ok(v) => p[k] = v,
                                    Err(m) => {
                                        err = Some(format!("{}: {m}", prop.name));
                                        break 'props;
                                    }
                                }
                            }
                        }
                    }
                }
                Kind::List { .. } => {
                    let n = toks
                        .next()
                        .and_then(|t| std::str::from_utf8(t).ok()?.parse::<u64>().ok());
                    let Some(n) = n else {
                        err = Some(format!("list {} has no valid length", prop.name));
                        break 'props;
                    };
                    for _ in 0..n {
                        if toks.next().is_none() {
                            err =
                                Some(format!("list {} is shorter than its length {n}", prop.name));
                            break 'props;
                        }
                    }
                }
            }
        }
        if err.is_none() && toks.next().is_some() {
            err = Some(format!(
                "more values than the {} properties of {} in the header",
                e.props.len(),
                e.name
            ));
        }
    }
    match err {
        Some(why) => Err(lines.error_at(no, why)),
        None => {
            if let Some(shape) = shape {
                // Without lists, a line read has one value per property.
                shape.note(e.props.len(), last_token(trim(line)));
            }
            Ok(p)
        }
    }
}

/// Buffered binary reader that turns a short read into a "truncated" error.
#[derive(Debug)]
struct BinaryReader {
    path: PathBuf,
    file: File,
    buf: Vec<u8>,
    pos: usize,
    len: usize,
    big_endian: bool,
}

impl BinaryReader {
    fn open(path: &Path, offset: u64, big_endian: bool) -> Result<Self, CloudError> {
        let mut file = File::open(path).map_err(|e| CloudError::io(path, e))?;
        file.seek(SeekFrom::Start(offset))
            .map_err(|e| CloudError::io(path, e))?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
            buf: vec![0; BINARY_BUFFER_BYTES],
            pos: 0,
            len: 0,
            big_endian,
        })
    }

    fn capacity(&self) -> usize {
        self.buf.len()
    }

    /// The next `n` bytes (`n` at most the capacity).
    fn take(&mut self, n: usize, what: &str) -> Result<&[u8], CloudError> {
        if self.len - self.pos < n {
            self.buf.copy_within(self.pos..self.len, 0);
            self.len -= self.pos;
            self.pos = 0;
            if n > self.buf.len() {
                self.buf.resize(n, 0);
            }
            while self.len < n {
                match self.file.read(&mut self.buf[self.len..]) {
                    Ok(0) => {
                        return Err(CloudError::invalid(
                            &self.path,
                            Format::Ply,
                            format!("truncated: the file ends inside a {what} record"),
                        ));
                    }
                    Ok(k) => self.len += k,
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                    Err(e) => return Err(CloudError::io(&self.path, e)),
                }
            }
        }
        let start = self.pos;
        self.pos += n;
        Ok(&self.buf[start..start + n])
    }

    /// Skips `n` bytes that the size check at open guarantees exist.
    fn skip(&mut self, n: u64) -> Result<(), CloudError> {
        let buffered = (self.len - self.pos) as u64;
        if n <= buffered {
            self.pos += n as usize;
            return Ok(());
        }
        let beyond = n - buffered;
        self.pos = 0;
        self.len = 0;
        let beyond = i64::try_from(beyond).map_err(|_| {
            CloudError::invalid(&self.path, Format::Ply, "an element is too large to skip")
        })?;
        self.file
            .seek(SeekFrom::Current(beyond))
            .map_err(|e| CloudError::io(&self.path, e))?;
        Ok(())
    }

    /// Skips `n` bytes, failing if the file ends first.
    fn skip_checked(&mut self, mut n: u64, what: &str) -> Result<(), CloudError> {
        let step = self.buf.len() as u64;
        while n > 0 {
            let k = n.min(step);
            self.take(k as usize, what)?;
            n -= k;
        }
        Ok(())
    }
}

/// Writes `points` as a PLY file with one `vertex` element of `double` x, y, z: binary
/// little-endian if `binary`, else ASCII with each coordinate in the shortest decimal form that
/// reads back to the same f64 (no precision is lost either way). Returns the number of points
/// written.
///
/// The vertex count goes in the header before the data, so the points are first written to an
/// anonymous temporary file next to `path`, then copied behind the header. A non-finite
/// coordinate stops the write with [`WriteError::NonFinite`] and `path` is not created.
pub fn write(
    path: &Path,
    points: impl IntoIterator<Item = [f64; 3]>,
    binary: bool,
) -> Result<u64, WriteError> {
    let mut body = super::pts::spill_file(path)?;
    let mut n = 0u64;
    {
        let mut w = std::io::BufWriter::with_capacity(WRITE_BUFFER_BYTES, &mut body);
        for p in points {
            WriteError::check(path, n, p)?;
            let r = if binary {
                w.write_all(&p[0].to_le_bytes())
                    .and_then(|()| w.write_all(&p[1].to_le_bytes()))
                    .and_then(|()| w.write_all(&p[2].to_le_bytes()))
            } else {
                writeln!(w, "{} {} {}", p[0], p[1], p[2])
            };
            r.map_err(|e| WriteError::io(path, e))?;
            n += 1;
        }
        w.flush().map_err(|e| WriteError::io(path, e))?;
    }
    let mut out = File::create(path).map_err(|e| WriteError::io(path, e))?;
    let encoding = if binary {
        "binary_little_endian"
    } else {
        "ascii"
    };
    write!(
        out,
        "ply\nformat {encoding} 1.0\ncomment written by damwatch\nelement vertex {n}\nproperty double x\nproperty double y\nproperty double z\nend_header\n"
    )
    .map_err(|e| WriteError::io(path, e))?;
    super::pts::copy_back(&mut body, &mut out, path)?;
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scalar_decoding_respects_endianness() {
        assert_eq!(Scalar::F32.decode(&1.5f32.to_be_bytes(), true), 1.5);
        assert_eq!(Scalar::F64.decode(&(-2.25f64).to_le_bytes(), false), -2.25);
        assert_eq!(Scalar::I16.decode(&(-3i16).to_be_bytes(), true), -3.0);
        assert_eq!(Scalar::U8.decode(&[200], false), 200.0);
    }

    #[test]
    fn min_record_bytes_per_encoding() {
        let e = Element {
            name: "face".into(),
            count: 1,
            props: vec![
                Property {
                    name: "vertex_indices".into(),
                    kind: Kind::List {
                        count: Scalar::U8,
                        item: Scalar::I32,
                    },
                },
                Property {
                    name: "q".into(),
                    kind: Kind::Scalar(Scalar::F64),
                },
            ],
        };
        assert_eq!(e.min_record_bytes(Encoding::LittleEndian), 1 + 8);
        assert_eq!(e.min_record_bytes(Encoding::Ascii), 4);
        assert_eq!(e.fixed_size(), None);
    }
}
