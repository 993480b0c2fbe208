//! Step 0: the structure frame, fitted once to the reference epoch and then frozen.
//!
//! In: the reference epoch's points (replayable: two passes), an optional approximate outward
//! direction and an optional crop distance. Out: a [`Frame`]: origin and the axes u (along the
//! structure, horizontal), v (up in the surface) and w (out of the surface), plus the extent of
//! the reference data in (u, v). The grid of fields lies in that frame, so it follows a vertical
//! wall or an inclined slope instead of world XY.

use crate::cloud::{PointChunk, spill::Replay};

use super::ClusterError;
use super::moments::Moments;
use super::pass::over_parts;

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

/// Builds the frame from the reference epoch: one pass for the plane, one for the extent.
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
    for part in over_parts(
        reference,
        |_, _| Ok(Moments::default()),
        |m, chunk| {
            m.merge(&Moments::of_f64_relative(&chunk.xyz, o));
            Ok(())
        },
    )? {
        m.merge(&part);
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
    let frame_ref = &frame;
    let (mut umin, mut vmin, mut umax, mut vmax) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for b in over_parts(
        reference,
        |_, _| Ok([f64::MAX, f64::MAX, f64::MIN, f64::MIN]),
        |b, chunk| {
            for p in &chunk.xyz {
                let q = frame_ref.to_frame(*p);
                if opts.max_offset.is_some_and(|mo| q[2].abs() > mo) {
                    continue;
                }
                b[0] = b[0].min(q[0]);
                b[1] = b[1].min(q[1]);
                b[2] = b[2].max(q[0]);
                b[3] = b[3].max(q[1]);
            }
            Ok(())
        },
    )? {
        umin = umin.min(b[0]);
        vmin = vmin.min(b[1]);
        umax = umax.max(b[2]);
        vmax = vmax.max(b[3]);
    }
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
