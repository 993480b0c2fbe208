//! Step 0: the structure frame, fitted once to the reference epoch and then frozen.
//!
//! In: the reference epoch's points (replayable: one pass for the plane, then a second over the
//! stretches of the file that can hold the extreme u and v, see [`extent`]), an optional
//! approximate outward direction and an optional crop distance. Out: a [`Frame`]: origin and the
//! axes u (along the structure, horizontal), v (up in the surface) and w (out of the surface),
//! plus the extent of the reference data in (u, v). The grid of fields lies in that frame, so it follows a vertical
//! wall or an inclined slope instead of world XY.

use crate::cloud::{PointChunk, spill::Replay};

use super::ClusterError;
use super::locate::Split;
use super::moments::Moments;
use super::pass::{MAX_PARTS, over_parts, over_parts_informed, over_ranges};

/// Which rule fixed the sign of the frame normal `w` (ALGORITHM.md step 0, first that applies).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Orientation {
    /// Toward the configured `outward` vector.
    Outward,
    /// Toward the scanner position(s) the file carries.
    Scanner,
    /// `w.z > 0` (an inclined surface: |w.z| ≥ 0.3).
    Up,
    /// `w.x + w.y ≥ 0` (a near-vertical surface with no other hint).
    XPlusY,
}

/// The structure frame. All vectors in the world frame of the reference file.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Frame {
    /// World coordinates of the frame origin (the minimum (u, v) of the reference points, at
    /// w = 0 on the reference plane), metres.
    pub origin: [f64; 3],
    /// Unit axis along the structure (horizontal unless the surface is near horizontal).
    pub u: [f64; 3],
    /// Unit axis "up" in the surface plane, `w × u`.
    pub v: [f64; 3],
    /// Unit normal of the reference plane, oriented by [`Frame::orientation`].
    pub w: [f64; 3],
    /// The rule that fixed the sign of `w`.
    pub orientation: Orientation,
    /// Extent of the reference data from the origin along (u, v), metres.
    pub size: [f64; 2],
    /// RMS of the reference points about the reference plane, metres (a curvature hint).
    pub plane_rms_m: f64,
}

impl Frame {
    /// World point to frame coordinates (u, v, w), metres, relative to the origin.
    #[inline]
    pub fn to_frame(&self, p: [f64; 3]) -> [f64; 3] {
        let d = [
            p[0] - self.origin[0],
            p[1] - self.origin[1],
            p[2] - self.origin[2],
        ];
        [dot(d, self.u), dot(d, self.v), dot(d, self.w)]
    }

    /// Frame coordinates back to a world point.
    #[inline]
    pub fn to_world(&self, q: [f64; 3]) -> [f64; 3] {
        let mut p = self.origin;
        for k in 0..3 {
            p[k] += q[0] * self.u[k] + q[1] * self.v[k] + q[2] * self.w[k];
        }
        p
    }

    /// A world direction to frame components.
    #[inline]
    pub fn dir_to_frame(&self, d: [f64; 3]) -> [f64; 3] {
        [dot(d, self.u), dot(d, self.v), dot(d, self.w)]
    }

    /// Frame components of a direction back to world.
    #[inline]
    pub fn dir_to_world(&self, q: [f64; 3]) -> [f64; 3] {
        let mut p = [0.0; 3];
        for k in 0..3 {
            p[k] = q[0] * self.u[k] + q[1] * self.v[k] + q[2] * self.w[k];
        }
        p
    }
}

/// Options for [`build_frame`].
#[derive(Debug, Clone, Copy, Default)]
pub struct FrameOptions {
    /// Approximate outward direction (any length, world frame).
    pub outward: Option<[f64; 3]>,
    /// Points farther than this from the reference plane (metres) do not count for the extent.
    pub max_offset: Option<f64>,
    /// A configured origin (world); otherwise the minimum (u, v) of the reference points.
    pub origin: Option<[f64; 3]>,
}

#[inline]
pub(crate) fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn normalize(a: [f64; 3]) -> Option<[f64; 3]> {
    let n = dot(a, a).sqrt();
    (n > 1e-12 && n.is_finite()).then(|| [a[0] / n, a[1] / n, a[2] / n])
}

/// Most segments [`SegmentBoxes`] keeps of an epoch (bigger segments for a bigger epoch): 72
/// bytes each, at most about 9.4 MB, freed before the fit.
const MAX_BOX_SEGMENTS: u64 = 1 << 17;

/// Share of the reference above which the extent pass reads everything instead of the segments
/// that can hold an extreme.
const MAX_EXTENT_SHARE: f64 = 0.6;

/// The first pass's record of one part, for finding the extent without a second full pass:
/// per segment of `1 << shift` consecutive points, their world bounding box and first point.
#[derive(Debug, Default)]
struct SegmentBoxes {
    shift: u32,
    /// (low corner, high corner, first point) per segment.
    boxes: Vec<[[f64; 3]; 3]>,
    /// Points of the part seen.
    read: u64,
    declared: Option<u64>,
}

impl SegmentBoxes {
    fn new(declared: Option<u64>) -> Self {
        // Segments of at least 128 points, at most MAX_BOX_SEGMENTS of them for the declared
        // count.
        let per = declared.unwrap_or(0).div_ceil(MAX_BOX_SEGMENTS).max(128);
        Self {
            shift: per.next_power_of_two().trailing_zeros(),
            declared,
            ..Self::default()
        }
    }

    fn add(&mut self, pts: &[[f64; 3]]) {
        let mut i = 0;
        while i < pts.len() {
            let at = self.read + i as u64;
            let seg = (at >> self.shift) as usize;
            let take = ((((seg as u64) + 1) << self.shift) - at).min((pts.len() - i) as u64);
            let piece = &pts[i..i + take as usize];
            let (mut lo, mut hi) = (piece[0], piece[0]);
            // Plain comparisons (points are finite): these compile to min/max instructions,
            // where `f64::min` adds NaN handling to every step.
            for p in piece {
                for k in 0..3 {
                    lo[k] = if p[k] < lo[k] { p[k] } else { lo[k] };
                    hi[k] = if p[k] > hi[k] { p[k] } else { hi[k] };
                }
            }
            match self.boxes.get_mut(seg) {
                Some(b) => {
                    for k in 0..3 {
                        b[0][k] = b[0][k].min(lo[k]);
                        b[1][k] = b[1][k].max(hi[k]);
                    }
                }
                None => self.boxes.push([lo, hi, piece[0]]),
            }
            i += take as usize;
        }
        self.read += pts.len() as u64;
    }
}

/// The extent in (u, v) of the points within the crop, `[umin, vmin, umax, vmax]`, and the
/// points read for it when not all were; the first pass's [`SegmentBoxes`] say where to look.
///
/// The first point of every segment (within the crop) gives bounds that the extremes cannot
/// miss: the smallest u among them is at least the true minimum, and so on. A segment whose box
/// (projected corner by corner) cannot reach past those bounds holds no extreme point and is
/// skipped; the rest are read, and their points give the extremes, the same values a pass over
/// every point would give. Scanned in lines or profiles, only the segments at the edges of the
/// structure remain (a few per cent); points in random order leave most segments, and then the
/// whole reference is read, as without the boxes.
fn extent(
    reference: &dyn Replay,
    frame: &Frame,
    max_offset: Option<f64>,
    boxes: &[SegmentBoxes],
) -> Result<([f64; 4], Option<u64>), ClusterError> {
    let kept = |q: [f64; 3]| !max_offset.is_some_and(|mo| q[2].abs() > mo);
    let step = |b: &mut [f64; 4], chunk: &PointChunk| {
        for p in &chunk.xyz {
            let q = frame.to_frame(*p);
            if !kept(q) {
                continue;
            }
            b[0] = b[0].min(q[0]);
            b[1] = b[1].min(q[1]);
            b[2] = b[2].max(q[0]);
            b[3] = b[3].max(q[1]);
        }
        Ok(())
    };
    let empty = || [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
    let merged = |parts: Vec<[f64; 4]>| {
        parts.into_iter().fold(empty(), |a, b| {
            [
                a[0].min(b[0]),
                a[1].min(b[1]),
                a[2].max(b[2]),
                a[3].max(b[3]),
            ]
        })
    };
    // The bounds from the first points.
    let mut bound = empty();
    for part in boxes {
        for b in &part.boxes {
            let q = frame.to_frame(b[2]);
            if kept(q) {
                bound = [
                    bound[0].min(q[0]),
                    bound[1].min(q[1]),
                    bound[2].max(q[0]),
                    bound[3].max(q[1]),
                ];
            }
        }
    }
    let total: u64 = boxes.iter().map(|p| p.read).sum();
    let split = Split {
        max_parts: MAX_PARTS,
        parts: boxes.len(),
        declared_points: boxes.first().and_then(|p| p.declared),
    };
    if bound[0] <= bound[2] {
        // Round-off of the corner projections (far below this for coordinates within a few
        // kilometres of the centroid): a segment on the edge of a bound is read.
        let tol = |x: f64| 1e-7 * (1.0 + x.abs());
        // How far a segment's box must reach to maybe hold each extreme.
        let reach = [
            bound[0] + tol(bound[0]),
            bound[1] + tol(bound[1]),
            bound[2] - tol(bound[2]),
            bound[3] - tol(bound[3]),
        ];
        let mut covered = 0u64;
        let mut ranges = Vec::with_capacity(boxes.len());
        for part in boxes {
            let mut rs: Vec<std::ops::Range<u64>> = Vec::new();
            for (s, b) in part.boxes.iter().enumerate() {
                let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
                for c in 0..8 {
                    let corner = [b[c & 1][0], b[(c >> 1) & 1][1], b[(c >> 2) & 1][2]];
                    let q = frame.to_frame(corner);
                    for k in 0..2 {
                        lo[k] = lo[k].min(q[k]);
                        hi[k] = hi[k].max(q[k]);
                    }
                }
                let can_hold_an_extreme = lo[0] <= reach[0]
                    || lo[1] <= reach[1]
                    || hi[0] >= reach[2]
                    || hi[1] >= reach[3];
                if !can_hold_an_extreme {
                    continue;
                }
                let a = (s as u64) << part.shift;
                let z = ((s as u64 + 1) << part.shift).min(part.read);
                covered += z - a;
                match rs.last_mut() {
                    Some(r) if r.end == a => r.end = z,
                    _ => rs.push(a..z),
                }
            }
            ranges.push(rs);
        }
        if (covered as f64) <= MAX_EXTENT_SHARE * total as f64 {
            let t = std::time::Instant::now();
            let parts = over_ranges(reference, &split, &ranges, vec![empty(); boxes.len()], step)?;
            tracing::debug!(
                points = covered,
                of = total,
                s = t.elapsed().as_secs_f64(),
                "frame extent from the edge segments"
            );
            return Ok((merged(parts), Some(covered)));
        }
    }
    Ok((
        merged(over_parts(reference, |_, _| Ok(empty()), step)?),
        None,
    ))
}

/// Builds the frame from the reference epoch: one pass for the plane, and the extent from the
/// edges that pass found (see [`extent`]).
pub fn build_frame(reference: &dyn Replay, opts: &FrameOptions) -> Result<Frame, ClusterError> {
    // Pass 1: moments in coordinates relative to the first point (local origin), per part of
    // the file and merged in file order (deterministic).
    // (Through `open_parts`: a spilled source spills now, so every pass splits the same.)
    let mut first = reference
        .open_parts(1)?
        .into_iter()
        .next()
        .ok_or_else(|| ClusterError::Frame("the reference epoch has no points".into()))?;
    let scan_origins: Vec<[f64; 3]> = first.info().scans.iter().filter_map(|s| s.origin).collect();
    let mut chunk = PointChunk::with_capacity(1);
    let local: Option<[f64; 3]> = loop {
        if !first.next_chunk(&mut chunk, 1)? {
            break None;
        }
        if let Some(p) = chunk.xyz.first() {
            break Some(*p);
        }
    };
    drop(first);
    let o = local.unwrap_or_default();
    let mut m = Moments::default();
    let mut boxes = Vec::new();
    for (part, b) in over_parts_informed(
        reference,
        MAX_PARTS,
        |_, _, info| Ok((Moments::default(), SegmentBoxes::new(info.declared_points))),
        |(m, b), chunk| {
            m.merge(&Moments::of_f64_relative(&chunk.xyz, o));
            b.add(&chunk.xyz);
            Ok(())
        },
    )? {
        m.merge(&part);
        boxes.push(b);
    }
    let local =
        local.ok_or_else(|| ClusterError::Frame("the reference epoch has no points".into()))?;
    let plane = m.plane().ok_or_else(|| {
        ClusterError::Frame(format!(
            "the reference epoch's {} points do not span a surface",
            m.n
        ))
    })?;
    let centroid = [
        local[0] + plane.centroid[0],
        local[1] + plane.centroid[1],
        local[2] + plane.centroid[2],
    ];
    let mut w = plane.normal;

    // Orientation, first rule that applies.
    let flip = |w: &mut [f64; 3]| *w = [-w[0], -w[1], -w[2]];
    let orientation = if let Some(out) = opts.outward.filter(|o| dot(*o, *o) > 0.0) {
        if dot(w, out) < 0.0 {
            flip(&mut w);
        }
        Orientation::Outward
    } else if !scan_origins.is_empty() {
        let k = scan_origins.len() as f64;
        let mut mean = [0.0; 3];
        for o in &scan_origins {
            for i in 0..3 {
                mean[i] += o[i] / k;
            }
        }
        let to_scanner = [
            mean[0] - centroid[0],
            mean[1] - centroid[1],
            mean[2] - centroid[2],
        ];
        if dot(w, to_scanner) < 0.0 {
            flip(&mut w);
        }
        Orientation::Scanner
    } else if w[2].abs() >= 0.3 {
        if w[2] < 0.0 {
            flip(&mut w);
        }
        Orientation::Up
    } else {
        if w[0] + w[1] < 0.0 {
            flip(&mut w);
        }
        Orientation::XPlusY
    };

    // In-plane axes. Within 5° of vertical, u is world x projected into the plane.
    let u = if w[2].abs() > 5f64.to_radians().cos() {
        let x = [1.0, 0.0, 0.0];
        let k = dot(x, w);
        normalize([x[0] - k * w[0], x[1] - k * w[1], x[2] - k * w[2]])
    } else {
        normalize(cross([0.0, 0.0, 1.0], w))
    }
    .ok_or_else(|| ClusterError::Frame("cannot build in-plane axes".into()))?;
    let v = cross(w, u);

    let mut frame = Frame {
        origin: centroid,
        u,
        v,
        w,
        orientation,
        size: [0.0, 0.0],
        plane_rms_m: plane.rms,
    };

    // Pass 2: extent in (u, v) of the points kept by the crop.
    let ([umin, vmin, umax, vmax], _) = extent(reference, &frame, opts.max_offset, &boxes)?;
    drop(boxes);
    if umin > umax || vmin > vmax {
        return Err(ClusterError::Frame(
            "no reference point lies within max_offset of the reference plane".into(),
        ));
    }
    let new_origin = match opts.origin {
        Some(o) => {
            // A configured origin is projected onto the reference plane.
            let q = frame.to_frame(o);
            frame.to_world([q[0], q[1], 0.0])
        }
        None => frame.to_world([umin, vmin, 0.0]),
    };
    let q0 = frame.to_frame(new_origin);
    frame.size = [umax - q0[0], vmax - q0[1]];
    frame.origin = new_origin;
    if !(frame.size[0] > 0.0 && frame.size[1] > 0.0) {
        return Err(ClusterError::Frame(format!(
            "the reference data spans {:.3} m × {:.3} m in the surface plane",
            frame.size[0], frame.size[1]
        )));
    }
    Ok(frame)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cloud::spill::MemoryCloud;

    /// A 30 m × 6 m wall turned 30° in world XY, scanned in horizontal lines 1 cm apart along the
    /// wall (2 cm steps), with 1 mm of noise and one point in 50 a bird 0.1–0.5 m in front.
    fn wall_lines(reversed_every_other: bool) -> Vec<[f64; 3]> {
        let (c, s) = (30f64.to_radians().cos(), 30f64.to_radians().sin());
        let mut seed = 12345u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut out = Vec::new();
        for line in 0..600 {
            let z = line as f64 * 0.01;
            for k in 0..1500 {
                let k = if reversed_every_other && line % 2 == 1 {
                    1499 - k
                } else {
                    k
                };
                let along = k as f64 * 0.02 + 0.01 * rnd();
                let mut off = 0.001 * (rnd() - 0.5);
                if rnd() < 0.02 {
                    off += 0.1 + 0.4 * rnd();
                }
                out.push([
                    500_000.0 + along * c - off * s,
                    5_600_000.0 + along * s + off * c,
                    300.0 + z,
                ]);
            }
        }
        out
    }

    /// The first pass's boxes of `cloud`, as [`build_frame`] records them.
    fn boxes_of(cloud: &MemoryCloud) -> Vec<SegmentBoxes> {
        over_parts_informed(
            cloud,
            MAX_PARTS,
            |_, _, info| Ok(SegmentBoxes::new(info.declared_points)),
            |b, chunk| {
                b.add(&chunk.xyz);
                Ok(())
            },
        )
        .unwrap()
    }

    fn brute_force(points: &[[f64; 3]], frame: &Frame, max_offset: Option<f64>) -> [f64; 4] {
        let mut b = [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
        for p in points {
            let q = frame.to_frame(*p);
            if max_offset.is_some_and(|mo| q[2].abs() > mo) {
                continue;
            }
            b = [
                b[0].min(q[0]),
                b[1].min(q[1]),
                b[2].max(q[0]),
                b[3].max(q[1]),
            ];
        }
        b
    }

    #[test]
    fn the_extent_from_the_edge_segments_is_the_extent_of_every_point() {
        for reversed in [false, true] {
            let points = wall_lines(reversed);
            let cloud = MemoryCloud::new(points.clone(), None);
            let frame = build_frame(&cloud, &FrameOptions::default()).unwrap();
            // Another origin than the final one, as in build_frame (the centroid there).
            let mut f = frame;
            f.origin = points[points.len() / 2];
            let boxes = boxes_of(&cloud);
            for crop in [None, Some(0.05), Some(1e-4)] {
                let (got, read) = extent(&cloud, &f, crop, &boxes).unwrap();
                // Exactly: the same points through the same arithmetic.
                assert_eq!(got, brute_force(&points, &f, crop), "{reversed} {crop:?}");
                // What is read: the segments that reach either end of a line (at most 2 × 128
                // of its 1 500 points, 17 %), plus the bottom and top lines (0.3 %); 6–9 % in
                // this run. With the 0.1 mm crop most first points are cut (1 mm noise), which
                // loosens the bounds: up to 60 % is allowed there (7 % in this run).
                let read = read.expect("the edges only, not every point");
                let share = read as f64 / points.len() as f64;
                let most = if crop == Some(1e-4) { 0.6 } else { 0.2 };
                assert!(share <= most, "{reversed} {crop:?}: {share}");
            }
        }
    }

    #[test]
    fn points_in_random_order_still_give_the_exact_extent() {
        let mut points = wall_lines(false);
        // A fixed shuffle: every segment then spans the whole wall, so every one is read.
        let mut seed = 7u64;
        for i in (1..points.len()).rev() {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
            points.swap(i, (seed >> 33) as usize % (i + 1));
        }
        let cloud = MemoryCloud::new(points.clone(), None);
        let frame = build_frame(&cloud, &FrameOptions::default()).unwrap();
        let boxes = boxes_of(&cloud);
        for crop in [None, Some(0.05)] {
            let (got, read) = extent(&cloud, &frame, crop, &boxes).unwrap();
            assert_eq!(got, brute_force(&points, &frame, crop));
            // Most segments' boxes span most of the wall: far more is read than in scan order
            // (or all of it, past the share where one full pass is as fast).
            let n = points.len() as u64;
            assert!(read.is_none_or(|r| r > n / 4), "{read:?} of {n}");
        }
    }

    #[test]
    fn segments_are_at_least_128_points_and_at_most_2_to_the_17_of_them() {
        assert_eq!(1u64 << SegmentBoxes::new(None).shift, 128);
        assert_eq!(1u64 << SegmentBoxes::new(Some(5_000_000)).shift, 128);
        let big = SegmentBoxes::new(Some(1 << 34));
        assert!((1u64 << 34) >> big.shift <= MAX_BOX_SEGMENTS);
    }
}
