//! Synthetic epochs of a wall or a slope with known per-field deformations.
//!
//! In: a [`SimSpec`] (geometry, scan spacing, noise, outliers, holes, per-field deformations,
//! acquisition time, seed). Out: a stream of world points ([`Simulation::points`],
//! [`Simulation::samples`], or the [`Replay`] implementation that feeds the cluster algorithm
//! without any file), or a file in any format a scanner's software exports (LAS, LAZ, E57, PLY,
//! XYZ, PTS, PTX: [`SimFormat`]) written by [`write_epoch`] with a `<stem>.truth.json` beside it
//! ([`SimTruth`]) that states what a correct analysis must find.
//!
//! Geometry follows damwatch's structure frame ([`crate::cluster::frame`]): for the outward unit
//! normal w, u = normalize(z_up × w) (horizontal, along the structure; within 5° of a horizontal
//! surface u is world x projected into the plane instead), v = w × u (up in the surface). The
//! surface coordinates (u, v) start at the bottom-left corner (0, 0), which sits at
//! [`SimSpec::origin`], and the points cover [0, size_u] × [0, size_v]. Fields are laid out by
//! damwatch's own [`Grid`] over that extent (ids `RRR_CCC`, row along v from the bottom, column
//! along u from the left, leftover strips narrower than half a cell merged into the last cell),
//! so a field id means the same rectangle here and in an analysis of the written file.
//!
//! Nothing holds a whole epoch: the scan lattice is cut into tiles of [`TILE_POINTS`] nodes along
//! a row, each with its own seeded random stream, so the iterator walks them in order and the
//! writer generates a slab of about [`WRITE_SLAB_POINTS`] points at a time, tiles in parallel,
//! with identical results.

use std::collections::BTreeMap;
use std::fmt;
use std::io::{self, BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use chrono::{DateTime, NaiveDate, TimeZone, Utc};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use rayon::prelude::*;

use crate::cloud::ascii::{self, Separator};
use crate::cloud::e57::{self, WriterScan};
use crate::cloud::spill::Replay;
use crate::cloud::{CloudError, Format, PointChunk, PointSource, ScanInfo, SourceInfo};
use crate::cloud::{ply, pts, ptx};
use crate::cluster::frame::{Frame, Orientation};
use crate::cluster::grid::{Grid, Layout, Rect};

/// Scale of the LAS integer coordinates, metres (0.1 mm: the quantisation error, σ = 0.03 mm per
/// axis, is negligible against any scanner's noise).
pub const LAS_SCALE_M: f64 = 0.0001;

/// Points per slab handed to the LAS writer: four LAZ chunks of 50 000 points, so the parallel
/// LAZ compressor has work for several cores, while the slab stays at 6 MB (30-byte records).
pub const WRITE_SLAB_POINTS: usize = 200_000;

/// Lattice nodes per tile: the unit of the random streams and of parallel generation.
pub const TILE_POINTS: u64 = 4096;

/// An epoch with more lattice points than this is refused (a mistyped spacing, not a scan).
pub const MAX_POINTS: u64 = 4_000_000_000;

/// Vegetation displaces its points outward by a uniform amount in this range, metres.
pub const VEGETATION_OFFSET_M: [f64; 2] = [0.02, 0.3];

/// Birds (and other things in the air) sit this far in front of the surface, metres, uniform.
pub const BIRD_OFFSET_M: [f64; 2] = [0.5, 5.0];

/// Default scanner distance in front of the surface centre, metres.
pub const DEFAULT_SCANNER_DISTANCE_M: f64 = 20.0;

/// Tilts are limited to this magnitude, gon (45°: beyond it the shear model is meaningless).
const MAX_TILT_GON: f64 = 50.0;

/// GPS time starts at 1980-01-06T00:00:00Z, which is this many seconds after the Unix epoch.
const GPS_EPOCH_UNIX_S: i64 = 315_964_800;

/// UTC dates (00:00:00) on which a leap second had just been inserted since the GPS epoch: GPS
/// time runs ahead of UTC by the number of these dates passed (18 since 2017-01-01).
const LEAP_SECOND_DATES: [(i32, u32, u32); 18] = [
    (1981, 7, 1),
    (1982, 7, 1),
    (1983, 7, 1),
    (1985, 7, 1),
    (1988, 1, 1),
    (1990, 1, 1),
    (1991, 1, 1),
    (1992, 7, 1),
    (1993, 7, 1),
    (1994, 7, 1),
    (1996, 1, 1),
    (1997, 7, 1),
    (1999, 1, 1),
    (2006, 1, 1),
    (2009, 1, 1),
    (2012, 7, 1),
    (2015, 7, 1),
    (2017, 1, 1),
];

// ---------------------------------------------------------------------------------------------
// Spec
// ---------------------------------------------------------------------------------------------

/// Which kind of surface is simulated.
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum SurfaceKind {
    /// A vertical wall; its outward normal is horizontal, toward the azimuth.
    #[default]
    Wall,
    /// A surface inclined `slope_deg` from horizontal; its outward normal points up and toward
    /// the azimuth.
    Slope,
}

impl fmt::Display for SurfaceKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            SurfaceKind::Wall => "wall",
            SurfaceKind::Slope => "slope",
        })
    }
}

/// A vegetated patch: a share of the points in the rectangle are displaced outward by
/// [`VEGETATION_OFFSET_M`], as plants in front of the surface.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Vegetation {
    /// The patch in surface coordinates (u, v), metres from the bottom-left corner.
    pub rect: Rect,
    /// Share of the patch's points that hit a plant, 0–1.
    pub fraction: f64,
}

/// The known deformation of one field, applied to every point in it (all terms add up along the
/// outward normal w; (u_c, v_c) is the field's centre).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FieldDeformation {
    /// Rotation about the field's centre line parallel to u, gon: w += (v − v_c)·tan θ.
    /// Positive: the upper part moves outward (damwatch's sign of `tilt_u_gon`).
    pub tilt_u_gon: f64,
    /// Rotation about the field's centre line parallel to v, gon: w −= (u − u_c)·tan φ
    /// (damwatch's sign of `tilt_v_gon`, the change of atan2(n_u, n_w)).
    pub tilt_v_gon: f64,
    /// Displacement along the outward normal, metres: w += d.
    pub offset_m: f64,
    /// Peak of a symmetric dome, metres: w += A·cos²(π(u − u_c)/L_u)·cos²(π(v − v_c)/L_v), A at
    /// the centre and 0 at the edges. A fitted plane does not tilt and moves by only A/4: the
    /// case where plane fits under-report a local change.
    pub bulge_m: f64,
}

impl FieldDeformation {
    /// True when every term is zero.
    pub fn is_zero(&self) -> bool {
        self.tilt_u_gon == 0.0
            && self.tilt_v_gon == 0.0
            && self.offset_m == 0.0
            && self.bulge_m == 0.0
    }
}

/// Everything that defines a synthetic epoch. Every key is optional in JSON (the defaults of
/// [`SimSpec::default`] fill in); unknown keys are an error.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimSpec {
    /// Wall or slope.
    pub kind: SurfaceKind,
    /// Azimuth of the outward normal's horizontal part, degrees from north (+y) clockwise toward
    /// east (+x). Ignored for a slope of 0°.
    pub azimuth_deg: f64,
    /// Inclination of a slope from horizontal, degrees, 0–90 (ignored for a wall).
    pub slope_deg: f64,
    /// Extent of the surface along (u, v), metres.
    pub size_m: [f64; 2],
    /// Scan spacing, metres: a regular lattice in (u, v) at this step.
    pub spacing_m: f64,
    /// Random jitter of each lattice point along u and v, as a fraction of the spacing (uniform in
    /// ±jitter·spacing/2), 0–1, so two epochs never share points.
    pub jitter: f64,
    /// World coordinates of the (0, 0) corner on the undeformed surface, metres.
    pub origin: [f64; 3],
    /// Noise along the normal (1σ), metres.
    pub noise_m: f64,
    /// Vegetated patches.
    pub vegetation: Vec<Vegetation>,
    /// Share of all points that are birds, 0–1, placed [`BIRD_OFFSET_M`] in front of the surface.
    pub birds: f64,
    /// Rectangles without points (windows, openings), in (u, v), metres.
    pub holes: Vec<Rect>,
    /// Field size (du, dv), metres: the grid the deformations are given on.
    pub field_size_m: [f64; 2],
    /// Known deformations by field id (`RRR_CCC`); fields not listed do not move.
    pub deformations: BTreeMap<String, FieldDeformation>,
    /// Scanner position, world, metres; default [`DEFAULT_SCANNER_DISTANCE_M`] in front of the
    /// surface centre.
    pub scanner: Option<[f64; 3]>,
    /// Acquisition time (RFC 3339 in JSON), written as the points' GPS time.
    pub acquired_at: DateTime<Utc>,
    /// Seed of the random streams: the same spec and seed give the same points.
    pub seed: u64,
}

impl Default for SimSpec {
    fn default() -> Self {
        Self {
            kind: SurfaceKind::Wall,
            azimuth_deg: 0.0,
            slope_deg: 30.0,
            size_m: [20.0, 10.0],
            spacing_m: 0.02,
            jitter: 0.5,
            origin: [500_000.0, 5_600_000.0, 100.0],
            noise_m: 0.003,
            vegetation: Vec::new(),
            birds: 0.0,
            holes: Vec::new(),
            field_size_m: [2.0, 2.0],
            deformations: BTreeMap::new(),
            scanner: None,
            acquired_at: default_acquired_at(),
            seed: 1,
        }
    }
}

/// A fixed default acquisition time, so that a spec without one still gives identical files.
fn default_acquired_at() -> DateTime<Utc> {
    Utc.with_ymd_and_hms(2025, 1, 1, 10, 0, 0)
        .single()
        .unwrap_or(DateTime::UNIX_EPOCH)
}

impl SimSpec {
    /// Validates the spec and prepares the generator.
    pub fn prepare(&self) -> Result<Simulation, SimError> {
        Simulation::new(self.clone())
    }

    /// The epoch's world points, generated lazily (see [`Simulation::points`]).
    pub fn points(&self) -> Result<impl Iterator<Item = [f64; 3]> + use<>, SimError> {
        Ok(self.prepare()?.points())
    }

    /// Reads a spec from a JSON file.
    pub fn read(path: &Path) -> Result<Self, SimError> {
        let text = std::fs::read_to_string(path).map_err(|e| SimError::io("read", path, e))?;
        serde_json::from_str(&text).map_err(|error| SimError::Json {
            path: path.to_path_buf(),
            error,
        })
    }
}

/// Why a simulation could not be prepared or written.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A value of the spec is out of range; the message names the key and the value.
    #[error("invalid simulation spec: {0}")]
    Spec(String),
    /// The operating system refused a read or write.
    #[error("cannot {action} {}: {error}", path.display())]
    Io {
        /// What was being done: `read`, `write`, `rename into place`.
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// The underlying error (part of the message, so not repeated as a source).
        error: io::Error,
    },
    /// The LAS writer failed.
    #[error("cannot write {}: {error}", path.display())]
    Las {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        error: las::Error,
    },
    /// The writer of another format (E57, PLY, PTS, PTX, ASCII) failed; `message` is its error,
    /// which names the hidden partial file the epoch was being written to.
    #[error("cannot write {}: {message}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// The writer's error.
        message: String,
    },
    /// A JSON spec or truth file is malformed (or the truth could not be serialised).
    #[error("{}: {error}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The underlying error, with line and column.
        error: serde_json::Error,
    },
}

impl SimError {
    fn io(action: &'static str, path: &Path, error: io::Error) -> Self {
        SimError::Io {
            action,
            path: path.to_path_buf(),
            error,
        }
    }

    fn las(path: &Path, error: las::Error) -> Self {
        SimError::Las {
            path: path.to_path_buf(),
            error,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Geometry
// ---------------------------------------------------------------------------------------------

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn normalize(a: [f64; 3]) -> [f64; 3] {
    let n = dot(a, a).sqrt();
    [a[0] / n, a[1] / n, a[2] / n]
}

/// The outward unit normal w and the in-plane axes (u, v) of a surface, world frame. The same
/// construction as [`crate::cluster::frame::build_frame`] applies to its fitted normal, so the
/// frame damwatch finds on the reference epoch has these axes (up to the fit's error).
pub fn surface_axes(kind: SurfaceKind, azimuth_deg: f64, slope_deg: f64) -> [[f64; 3]; 3] {
    let az = azimuth_deg.to_radians();
    let w = match kind {
        SurfaceKind::Wall => [az.sin(), az.cos(), 0.0],
        SurfaceKind::Slope => {
            let s = slope_deg.to_radians();
            [s.sin() * az.sin(), s.sin() * az.cos(), s.cos()]
        }
    };
    // Near-horizontal surfaces: z × w degenerates, so damwatch takes world x projected into the
    // plane (frame.rs, the 5° rule); do the same so field ids match.
    let u = if w[2].abs() > 5f64.to_radians().cos() {
        let k = w[0];
        normalize([1.0 - k * w[0], -k * w[1], -k * w[2]])
    } else {
        normalize(cross([0.0, 0.0, 1.0], w))
    };
    let v = cross(w, u);
    // Adding 0.0 turns -0.0 into 0.0, which keeps the truth JSON readable.
    [u.map(|x| x + 0.0), v.map(|x| x + 0.0), w.map(|x| x + 0.0)]
}

/// Maps a jittered coordinate back into [0, size] by reflection at the edges, which keeps the
/// point density uniform up to the edge and the extent exactly [0, size].
#[inline]
fn reflect(x: f64, size: f64) -> f64 {
    let x = if x < 0.0 { -x } else { x };
    let x = if x > size { 2.0 * size - x } else { x };
    x.clamp(0.0, size)
}

/// The random stream of one tile (TILE_POINTS consecutive nodes of one lattice row), from the
/// seed by SplitMix64 mixing: tiles are independent, so they can be generated in any order or in
/// parallel, and a point never depends on how the epoch is chunked.
fn tile_rng(seed: u64, row: u64, tile: u64) -> SmallRng {
    let mix = |mut z: u64| {
        z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    SmallRng::seed_from_u64(mix(mix(mix(seed) ^ row) ^ tile))
}

/// Number of lattice positions over [0, size] at `spacing`: 0, s, 2s, … ≤ size (a relative
/// tolerance keeps `size` itself when it is a multiple of the spacing up to round-off).
fn lattice_count(size: f64, spacing: f64) -> u64 {
    (size / spacing + 1e-9).floor() as u64 + 1
}

// ---------------------------------------------------------------------------------------------
// GPS time
// ---------------------------------------------------------------------------------------------

fn leap_seconds_at(unix_s: i64) -> i64 {
    LEAP_SECOND_DATES
        .iter()
        .filter_map(|&(y, m, d)| NaiveDate::from_ymd_opt(y, m, d))
        .filter_map(|d| d.and_hms_opt(0, 0, 0))
        .filter(|d| d.and_utc().timestamp() <= unix_s)
        .count() as i64
}

/// Adjusted standard GPS time of a UTC instant, seconds: GPS seconds since 1980-01-06 − 10⁹, with
/// GPS = UTC + the leap seconds inserted since 1980 (18 since 2017). This is what LAS 1.4 stores
/// when bit 0 of the global encoding is set.
pub fn gps_adjusted_time(t: DateTime<Utc>) -> f64 {
    let unix = t.timestamp();
    let whole = unix - GPS_EPOCH_UNIX_S + leap_seconds_at(unix) - 1_000_000_000;
    whole as f64 + f64::from(t.timestamp_subsec_nanos()) * 1e-9
}

/// The UTC instant of an adjusted standard GPS time (the inverse of [`gps_adjusted_time`]),
/// rounded to the microsecond; `None` if it is not finite or out of chrono's range.
pub fn utc_from_gps_adjusted(gps_adjusted_s: f64) -> Option<DateTime<Utc>> {
    if !gps_adjusted_s.is_finite() || gps_adjusted_s.abs() > 1e15 {
        return None;
    }
    let micros = ((gps_adjusted_s + 1e9) * 1e6).round() as i64;
    let gps_unix_us = micros.checked_add(GPS_EPOCH_UNIX_S.checked_mul(1_000_000)?)?;
    // The leap count depends on the UTC time being found; two rounds settle it (the count only
    // changes once per leap second).
    let mut leap = 18;
    for _ in 0..2 {
        leap = leap_seconds_at((gps_unix_us / 1_000_000) - leap);
    }
    DateTime::from_timestamp_micros(gps_unix_us - leap * 1_000_000)
}

// ---------------------------------------------------------------------------------------------
// Simulation
// ---------------------------------------------------------------------------------------------

/// One field's deformation, prepared for evaluation at a point.
#[derive(Debug, Clone, Copy)]
struct CellDeform {
    centre: [f64; 2],
    size: [f64; 2],
    tan_tilt_u: f64,
    tan_tilt_v: f64,
    offset_m: f64,
    bulge_m: f64,
}

impl CellDeform {
    #[inline]
    fn w(&self, u: f64, v: f64) -> f64 {
        let du = u - self.centre[0];
        let dv = v - self.centre[1];
        let mut w = self.offset_m + dv * self.tan_tilt_u - du * self.tan_tilt_v;
        if self.bulge_m != 0.0 {
            let cu = (std::f64::consts::PI * du / self.size[0]).cos();
            let cv = (std::f64::consts::PI * dv / self.size[1]).cos();
            w += self.bulge_m * cu * cu * cv * cv;
        }
        w
    }
}

#[derive(Debug)]
struct Inner {
    spec: SimSpec,
    frame: Frame,
    grid: Grid,
    /// Per grid cell, its deformation if it has one.
    cells: Vec<Option<CellDeform>>,
    n_u: u64,
    n_v: u64,
    scanner: [f64; 3],
    gps_time: f64,
    info: SourceInfo,
}

/// A validated [`SimSpec`] ready to generate points. Cheap to clone (shared).
#[derive(Debug, Clone)]
pub struct Simulation {
    inner: Arc<Inner>,
}

/// What a generated point is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SampleKind {
    /// On the (possibly deformed) surface, with noise.
    Surface,
    /// On a plant in a vegetated patch.
    Vegetation,
    /// In the air in front of the surface.
    Bird,
}

/// One generated point with its ground truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimSample {
    /// World coordinates, metres.
    pub xyz: [f64; 3],
    /// Surface coordinates (u, v) from the bottom-left corner and w along the outward normal from
    /// the undeformed plane, metres.
    pub uvw: [f64; 3],
    /// What the point is.
    pub kind: SampleKind,
}

/// How many points of each kind an epoch holds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PointCounts {
    /// All points.
    pub total: u64,
    /// Surface points.
    pub surface: u64,
    /// Vegetation points.
    pub vegetation: u64,
    /// Bird points.
    pub birds: u64,
}

impl PointCounts {
    fn merge(&mut self, o: &PointCounts) {
        self.total += o.total;
        self.surface += o.surface;
        self.vegetation += o.vegetation;
        self.birds += o.birds;
    }

    fn add(&mut self, kind: SampleKind) {
        self.total += 1;
        match kind {
            SampleKind::Surface => self.surface += 1,
            SampleKind::Vegetation => self.vegetation += 1,
            SampleKind::Bird => self.birds += 1,
        }
    }
}

fn check_finite(name: &str, v: f64) -> Result<(), SimError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(SimError::Spec(format!("{name} must be finite, got {v}")))
    }
}

fn check_fraction(name: &str, v: f64) -> Result<(), SimError> {
    if (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        Err(SimError::Spec(format!(
            "{name} must be within 0–1, got {v}"
        )))
    }
}

fn check_rect(name: &str, r: &Rect) -> Result<(), SimError> {
    let ok = [r.u0, r.v0, r.u1, r.v1].iter().all(|x| x.is_finite()) && r.u1 > r.u0 && r.v1 > r.v0;
    if ok {
        Ok(())
    } else {
        Err(SimError::Spec(format!(
            "{name} must have u0 < u1 and v0 < v1, got u {}–{}, v {}–{}",
            r.u0, r.u1, r.v0, r.v1
        )))
    }
}

impl Simulation {
    /// Validates `spec` (every range, every field id) and prepares the generator.
    pub fn new(spec: SimSpec) -> Result<Self, SimError> {
        let [su, sv] = spec.size_m;
        if !(su > 0.0 && sv > 0.0 && su.is_finite() && sv.is_finite()) {
            return Err(SimError::Spec(format!(
                "size_m must be positive metres, got {su} × {sv}"
            )));
        }
        // LAS holds 0.1 mm integers in i32: ±214 km around the offset. 100 km per side keeps
        // every point of the surface (and its deformations) inside.
        if su > 100_000.0 || sv > 100_000.0 {
            return Err(SimError::Spec(format!(
                "size_m must be at most 100 km per side, got {su} × {sv}"
            )));
        }
        let s = spec.spacing_m;
        if !(s > 0.0 && s.is_finite()) {
            return Err(SimError::Spec(format!(
                "spacing_m must be positive metres, got {s}"
            )));
        }
        let n_u = lattice_count(su, s);
        let n_v = lattice_count(sv, s);
        if n_u.saturating_mul(n_v) > MAX_POINTS {
            return Err(SimError::Spec(format!(
                "{su} m × {sv} m at {s} m spacing is {} × {} points, more than {MAX_POINTS}",
                n_u, n_v
            )));
        }
        check_fraction("jitter", spec.jitter)?;
        for (k, o) in spec.origin.iter().enumerate() {
            check_finite(&format!("origin[{k}]"), *o)?;
        }
        check_finite("azimuth_deg", spec.azimuth_deg)?;
        if spec.kind == SurfaceKind::Slope && !(0.0..=90.0).contains(&spec.slope_deg) {
            return Err(SimError::Spec(format!(
                "slope_deg must be within 0–90, got {}",
                spec.slope_deg
            )));
        }
        if !(spec.noise_m >= 0.0 && spec.noise_m <= 10.0) {
            return Err(SimError::Spec(format!(
                "noise_m must be within 0–10 m, got {}",
                spec.noise_m
            )));
        }
        check_fraction("birds", spec.birds)?;
        for (k, veg) in spec.vegetation.iter().enumerate() {
            check_rect(&format!("vegetation[{k}]"), &veg.rect)?;
            check_fraction(&format!("vegetation[{k}].fraction"), veg.fraction)?;
        }
        for (k, h) in spec.holes.iter().enumerate() {
            check_rect(&format!("holes[{k}]"), h)?;
        }
        let [fu, fv] = spec.field_size_m;
        if !(fu > 0.0 && fv > 0.0 && fu.is_finite() && fv.is_finite()) {
            return Err(SimError::Spec(format!(
                "field_size_m must be positive metres, got {fu} × {fv}"
            )));
        }
        if let Some(p) = spec.scanner {
            for (k, o) in p.iter().enumerate() {
                check_finite(&format!("scanner[{k}]"), *o)?;
            }
        }
        if spec.acquired_at.timestamp() < GPS_EPOCH_UNIX_S {
            return Err(SimError::Spec(format!(
                "acquired_at must be after the GPS epoch 1980-01-06, got {}",
                spec.acquired_at.to_rfc3339()
            )));
        }

        let [u, v, w] = surface_axes(spec.kind, spec.azimuth_deg, spec.slope_deg);
        let frame = Frame {
            origin: spec.origin,
            u,
            v,
            w,
            orientation: Orientation::Outward,
            size: spec.size_m,
            plane_rms_m: spec.noise_m,
        };
        let layout = Layout {
            field_size: spec.field_size_m,
            grid: true,
            named: Vec::new(),
            exclusions: Vec::new(),
            max_offset: None,
        };
        let grid = Grid::new(&frame, &layout).map_err(|e| SimError::Spec(e.to_string()))?;
        let mut cells: Vec<Option<CellDeform>> = vec![None; grid.n_cells];
        for (id, d) in &spec.deformations {
            let idx = grid
                .index_of(id)
                .filter(|&i| i < grid.n_cells)
                .ok_or_else(|| {
                    SimError::Spec(format!(
                        "deformations: field {id:?} is not in the grid of {} rows × {} columns \
                     (ids 000_000 to {:03}_{:03}, row along v from the bottom, column along u)",
                        grid.rows(),
                        grid.cols(),
                        grid.rows().saturating_sub(1),
                        grid.cols().saturating_sub(1)
                    ))
                })?;
            for (name, val) in [
                ("tilt_u_gon", d.tilt_u_gon),
                ("tilt_v_gon", d.tilt_v_gon),
                ("offset_m", d.offset_m),
                ("bulge_m", d.bulge_m),
            ] {
                check_finite(&format!("deformations.{id}.{name}"), val)?;
            }
            for (name, val) in [("tilt_u_gon", d.tilt_u_gon), ("tilt_v_gon", d.tilt_v_gon)] {
                if val.abs() > MAX_TILT_GON {
                    return Err(SimError::Spec(format!(
                        "deformations.{id}.{name} must be within ±{MAX_TILT_GON} gon, got {val}"
                    )));
                }
            }
            for (name, val) in [("offset_m", d.offset_m), ("bulge_m", d.bulge_m)] {
                if val.abs() > 1000.0 {
                    return Err(SimError::Spec(format!(
                        "deformations.{id}.{name} must be within ±1000 m, got {val}"
                    )));
                }
            }
            if d.is_zero() {
                continue;
            }
            let r = grid.fields[idx].rect;
            let gon = std::f64::consts::PI / 200.0;
            cells[idx] = Some(CellDeform {
                centre: grid.fields[idx].centre(),
                size: [r.u1 - r.u0, r.v1 - r.v0],
                tan_tilt_u: (d.tilt_u_gon * gon).tan(),
                tan_tilt_v: (d.tilt_v_gon * gon).tan(),
                offset_m: d.offset_m,
                bulge_m: d.bulge_m,
            });
        }
        let scanner = spec
            .scanner
            .unwrap_or_else(|| frame.to_world([su / 2.0, sv / 2.0, DEFAULT_SCANNER_DISTANCE_M]));
        let gps_time = gps_adjusted_time(spec.acquired_at);
        let info = SourceInfo {
            path: PathBuf::from(format!("<simulated {} seed {}>", spec.kind, spec.seed)),
            // The simulator's native output; a simulated source has no file format of its own.
            format: Format::Las,
            declared_points: None,
            scans: vec![ScanInfo {
                points: None,
                origin: Some(scanner),
            }],
            acquired_at: Some(spec.acquired_at),
        };
        Ok(Self {
            inner: Arc::new(Inner {
                spec,
                frame,
                grid,
                cells,
                n_u,
                n_v,
                scanner,
                gps_time,
                info,
            }),
        })
    }

    /// The spec it was made from.
    pub fn spec(&self) -> &SimSpec {
        &self.inner.spec
    }

    /// The true structure frame: origin at the (0, 0) corner, axes u, v, w, extent `size_m`.
    /// Its orientation is [`Orientation::Outward`]: pass `w` as the analysis's `outward` to make
    /// damwatch orient its normal the same way (a LAS file carries no scanner position).
    pub fn frame(&self) -> &Frame {
        &self.inner.frame
    }

    /// The grid of fields the deformations are given on (damwatch's own [`Grid`]).
    pub fn grid(&self) -> &Grid {
        &self.inner.grid
    }

    /// Scanner position, world, metres.
    pub fn scanner(&self) -> [f64; 3] {
        self.inner.scanner
    }

    /// Adjusted standard GPS time of the acquisition, seconds (see [`gps_adjusted_time`]).
    pub fn gps_time(&self) -> f64 {
        self.inner.gps_time
    }

    /// Lattice positions along u and v (before holes).
    pub fn lattice(&self) -> [u64; 2] {
        [self.inner.n_u, self.inner.n_v]
    }

    /// The deformation along w at surface point (u, v), metres (0 outside deformed fields).
    pub fn deformation_at(&self, u: f64, v: f64) -> f64 {
        let inner = &self.inner;
        inner
            .grid
            .cell(u, v)
            .and_then(|c| inner.cells.get(c).copied().flatten())
            .map_or(0.0, |d| d.w(u, v))
    }

    /// Every generated point with its ground truth, lazily, row by row from the bottom.
    pub fn samples(&self) -> Samples {
        Samples {
            sim: self.clone(),
            row: 0,
            col: 0,
            rng: tile_rng(self.inner.spec.seed, 0, 0),
        }
    }

    /// The epoch's world points, lazily: memory stays flat whatever the point count.
    pub fn points(&self) -> impl Iterator<Item = [f64; 3]> + use<> {
        self.samples().map(|s| s.xyz)
    }

    /// The ground truth (without point counts: those come from a generation pass, see
    /// [`write_epoch`]).
    pub fn truth(&self) -> SimTruth {
        let inner = &self.inner;
        let mut fields = BTreeMap::new();
        for f in &inner.grid.fields[..inner.grid.n_cells] {
            let d = inner
                .spec
                .deformations
                .get(&f.id)
                .copied()
                .unwrap_or_default();
            fields.insert(
                f.id.clone(),
                FieldTruth {
                    row: f.row.unwrap_or(0),
                    col: f.col.unwrap_or(0),
                    rect: f.rect,
                    tilt_u_gon: d.tilt_u_gon,
                    tilt_v_gon: d.tilt_v_gon,
                    offset_m: d.offset_m,
                    bulge_m: d.bulge_m,
                    // Mean of the cos² dome over its rectangle is A·(1/2)·(1/2); the tilts'
                    // shear averages to zero about the centre.
                    plane_offset_m: d.offset_m + d.bulge_m / 4.0,
                },
            );
        }
        SimTruth {
            spec: inner.spec.clone(),
            frame: inner.frame,
            field_size_m: inner.spec.field_size_m,
            grid_rows: inner.grid.rows() as u32,
            grid_cols: inner.grid.cols() as u32,
            scanner: inner.scanner,
            gps_time_adjusted_s: inner.gps_time,
            file: None,
            format: None,
            counts: None,
            bounds_min: None,
            bounds_max: None,
            fields,
        }
    }
}

/// The lazy generator behind [`Simulation::samples`].
#[derive(Debug)]
pub struct Samples {
    sim: Simulation,
    row: u64,
    col: u64,
    rng: SmallRng,
}

impl Inner {
    /// The point of lattice node (row, col), drawing from the tile's stream `rng`; `None` when it
    /// falls into a hole. The only place a point is made, so the sequential iterator and the
    /// parallel writer give the same points.
    #[inline]
    fn sample(&self, rng: &mut SmallRng, row: u64, col: u64) -> Option<SimSample> {
        let spec = &self.spec;
        let s = spec.spacing_m;
        let jitter_m = spec.jitter * s;
        let ju: f64 = rng.random::<f64>() - 0.5;
        let jv: f64 = rng.random::<f64>() - 0.5;
        let u = reflect(col as f64 * s + ju * jitter_m, spec.size_m[0]);
        let v = reflect(row as f64 * s + jv * jitter_m, spec.size_m[1]);
        if spec.holes.iter().any(|h| h.contains(u, v)) {
            return None;
        }
        let z: f64 = rng.sample(StandardNormal);
        let mut w = spec.noise_m * z;
        if let Some(c) = self.grid.cell(u, v)
            && let Some(d) = self.cells.get(c).copied().flatten()
        {
            w += d.w(u, v);
        }
        // A bird is in the air whatever grows below it, so it is drawn first and a plant only
        // where no bird is.
        let mut kind = SampleKind::Surface;
        if spec.birds > 0.0 && rng.random::<f64>() < spec.birds {
            w += rng.random_range(BIRD_OFFSET_M[0]..BIRD_OFFSET_M[1]);
            kind = SampleKind::Bird;
        } else if let Some(p) = spec.vegetation.iter().find(|p| p.rect.contains(u, v))
            && rng.random::<f64>() < p.fraction
        {
            w += rng.random_range(VEGETATION_OFFSET_M[0]..VEGETATION_OFFSET_M[1]);
            kind = SampleKind::Vegetation;
        }
        Some(SimSample {
            xyz: self.frame.to_world([u, v, w]),
            uvw: [u, v, w],
            kind,
        })
    }

    /// Tiles per lattice row.
    fn tiles_per_row(&self) -> u64 {
        self.n_u.div_ceil(TILE_POINTS)
    }
}

impl Iterator for Samples {
    type Item = SimSample;

    fn next(&mut self) -> Option<SimSample> {
        let inner = &*self.sim.inner;
        loop {
            if self.row >= inner.n_v {
                return None;
            }
            if self.col >= inner.n_u {
                self.row += 1;
                self.col = 0;
                continue;
            }
            if self.col.is_multiple_of(TILE_POINTS) {
                self.rng = tile_rng(inner.spec.seed, self.row, self.col / TILE_POINTS);
            }
            let col = self.col;
            self.col += 1;
            if let Some(p) = inner.sample(&mut self.rng, self.row, col) {
                return Some(p);
            }
        }
    }
}

/// A [`PointSource`] over a simulation: the cluster algorithm reads it like a file, with the
/// scanner position as the scan origin and the acquisition time.
struct SimSource {
    samples: Samples,
}

impl PointSource for SimSource {
    fn info(&self) -> &SourceInfo {
        &self.samples.sim.inner.info
    }

    fn next_chunk(
        &mut self,
        chunk: &mut PointChunk,
        max_points: usize,
    ) -> Result<bool, CloudError> {
        chunk.xyz.clear();
        chunk.scan = 0;
        let max = max_points.max(1);
        for s in self.samples.by_ref() {
            chunk.xyz.push(s.xyz);
            if chunk.xyz.len() >= max {
                break;
            }
        }
        Ok(!chunk.xyz.is_empty())
    }
}

impl Replay for Simulation {
    fn open(&self) -> Result<Box<dyn PointSource>, CloudError> {
        Ok(Box::new(SimSource {
            samples: self.samples(),
        }))
    }
}

// ---------------------------------------------------------------------------------------------
// Truth
// ---------------------------------------------------------------------------------------------

/// One field's known deformation and extent.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FieldTruth {
    /// Grid row (along v, from the bottom, zero-based).
    pub row: u32,
    /// Grid column (along u, from the left, zero-based).
    pub col: u32,
    /// Extent in (u, v), metres.
    pub rect: Rect,
    /// True tilt about u, gon (damwatch's sign).
    pub tilt_u_gon: f64,
    /// True tilt about v, gon (damwatch's sign).
    pub tilt_v_gon: f64,
    /// True displacement along the outward normal, metres.
    pub offset_m: f64,
    /// Peak of the dome, metres.
    pub bulge_m: f64,
    /// Displacement a plane fit over the whole, fully covered field should find:
    /// `offset_m + bulge_m / 4`, metres.
    pub plane_offset_m: f64,
}

/// Everything a correct analysis of a simulated epoch must find; written beside the epoch as
/// `<stem>.truth.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SimTruth {
    /// The spec the epoch was made from (enough to regenerate it).
    pub spec: SimSpec,
    /// The true frame: origin = the (0, 0) corner (world), u, v, w (world unit vectors), size.
    pub frame: Frame,
    /// Field size, metres.
    pub field_size_m: [f64; 2],
    /// Grid rows.
    pub grid_rows: u32,
    /// Grid columns.
    pub grid_cols: u32,
    /// Scanner position, world, metres.
    pub scanner: [f64; 3],
    /// The points' GPS time: adjusted standard GPS time of `spec.acquired_at`, seconds.
    pub gps_time_adjusted_s: f64,
    /// The epoch file's name (no directory), when written.
    pub file: Option<String>,
    /// Its format, when written.
    pub format: Option<SimFormat>,
    /// Points written, by kind.
    pub counts: Option<PointCounts>,
    /// Minimum of the written coordinates, world, metres: for LAS/LAZ the header's (on the
    /// 0.1 mm grid), for XYZ/PTS the extremes rounded to [`TEXT_DECIMALS`], for E57/PLY/PTX the
    /// extremes of the generated coordinates (which those files store to f64 or 1 µm).
    pub bounds_min: Option<[f64; 3]>,
    /// Maximum of the written coordinates, world, metres (as for `bounds_min`).
    pub bounds_max: Option<[f64; 3]>,
    /// Every grid field by id, deformed or not.
    pub fields: BTreeMap<String, FieldTruth>,
}

impl SimTruth {
    /// Reads a truth file.
    pub fn read(path: &Path) -> Result<Self, SimError> {
        let text = std::fs::read_to_string(path).map_err(|e| SimError::io("read", path, e))?;
        serde_json::from_str(&text).map_err(|error| SimError::Json {
            path: path.to_path_buf(),
            error,
        })
    }
}

/// Where the truth of an epoch file goes: `epoch.las` → `epoch.truth.json`, same folder (so
/// `epoch.las` and `epoch.laz` in one folder share a truth file: the later write wins).
pub fn truth_path(epoch: &Path) -> PathBuf {
    let stem = epoch
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "epoch".into());
    epoch.with_file_name(format!("{stem}.truth.json"))
}

// ---------------------------------------------------------------------------------------------
// Writing
// ---------------------------------------------------------------------------------------------

/// A file format the simulator writes. Every format gets the same points (the same spec and
/// seed give the same generated coordinates); they differ only in what the file stores:
///
/// | format | coordinates stored | rounding of a world coordinate |
/// |---|---|---|
/// | `las`, `laz` | i32 × 0.1 mm around whole-metre offsets | ≤ 0.05 mm |
/// | `e57` | f64, scanner-local, with a translation pose | none (f64 round trip) |
/// | `ply` | f64 (`property double`), binary little-endian | none |
/// | `xyz`, `pts` | text, [`TEXT_DECIMALS`] decimals | ≤ 0.05 mm (the LAS lattice) |
/// | `ptx` | text, scanner-local, 6 decimals, with the scanner pose | ≤ 0.5 µm |
///
/// E57 and PTX carry the scanner position ([`SimSpec::scanner`]) as the scan's pose, so an
/// analysis of them can orient the frame toward the scanner without `--outward`.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum SimFormat {
    /// LAS 1.4, point format 6, uncompressed.
    Las,
    /// LAS 1.4, point format 6, LASzip-compressed.
    Laz,
    /// ASTM E57: one scan, double-precision Cartesian coordinates relative to the scanner, the
    /// scanner position as its pose, the acquisition time as its start.
    E57,
    /// PLY, binary little-endian, one `vertex` element of double x, y, z.
    Ply,
    /// ASCII `x y z` lines, [`TEXT_DECIMALS`] decimals, no header.
    Xyz,
    /// Leica PTS: a count line, then `x y z` lines with [`TEXT_DECIMALS`] decimals.
    Pts,
    /// Leica PTX: one scan with the scanner position and axes in its header, scanner-local
    /// coordinates (6 decimals).
    Ptx,
}

/// Decimals of the text formats (`xyz`, `pts`): 4 = 0.1 mm, the LAS lattice (whose offsets are
/// whole metres), so those files store the same coordinates as a LAS file of the same epoch.
pub const TEXT_DECIMALS: usize = 4;

impl SimFormat {
    /// Every format, for help texts and extension lookup.
    pub const ALL: [SimFormat; 7] = [
        SimFormat::Las,
        SimFormat::Laz,
        SimFormat::E57,
        SimFormat::Ply,
        SimFormat::Xyz,
        SimFormat::Pts,
        SimFormat::Ptx,
    ];

    /// The lowercase name used on the command line and in JSON.
    pub fn name(self) -> &'static str {
        match self {
            SimFormat::Las => "las",
            SimFormat::Laz => "laz",
            SimFormat::E57 => "e57",
            SimFormat::Ply => "ply",
            SimFormat::Xyz => "xyz",
            SimFormat::Pts => "pts",
            SimFormat::Ptx => "ptx",
        }
    }

    /// The file extension (without the dot).
    pub fn extension(self) -> &'static str {
        self.name()
    }

    /// The format a path's extension names, if any (case-insensitive).
    pub fn from_path(path: &Path) -> Option<Self> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        Self::ALL.into_iter().find(|f| f.extension() == ext)
    }

    /// Whether the file carries the scanner position (as the scan's pose).
    pub fn has_scanner(self) -> bool {
        matches!(self, SimFormat::E57 | SimFormat::Ptx)
    }
}

impl fmt::Display for SimFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A `Write + Seek` that remembers the first I/O error and swallows everything after it, so the
/// LAS writer (whose `Drop` panics when closing fails) never sees a failure; the caller checks
/// [`Sink::error`] instead.
struct Sink {
    inner: BufWriter<std::fs::File>,
    error: Option<io::Error>,
    /// Set with `error`, readable while the LAS writer owns the sink.
    failed: Arc<AtomicBool>,
}

impl Sink {
    fn fail(&mut self, e: io::Error) {
        self.error = Some(e);
        self.failed.store(true, Ordering::Relaxed);
    }
}

impl Write for Sink {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        if self.error.is_none()
            && let Err(e) = self.inner.write_all(buf)
        {
            self.fail(e);
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        if self.error.is_none()
            && let Err(e) = self.inner.flush()
        {
            self.fail(e);
        }
        Ok(())
    }
}

impl Seek for Sink {
    fn seek(&mut self, pos: SeekFrom) -> io::Result<u64> {
        if self.error.is_some() {
            return Ok(0);
        }
        match self.inner.seek(pos) {
            Ok(p) => Ok(p),
            Err(e) => {
                self.fail(e);
                Ok(0)
            }
        }
    }
}

/// What a format writer reports back.
struct Written {
    counts: PointCounts,
    bounds_min: [f64; 3],
    bounds_max: [f64; 3],
}

/// Writes one simulated epoch to `path` in `format`, and its truth to [`truth_path`]`(path)`.
///
/// Both files are written under a hidden temporary name in the same folder and renamed into
/// place, the truth first: a watcher of the folder never sees a partial epoch, and when the epoch
/// appears its truth is already there.
pub fn write_epoch(spec: &SimSpec, path: &Path, format: SimFormat) -> Result<SimTruth, SimError> {
    let sim = spec.prepare()?;
    sim.write(path, format)
}

impl Simulation {
    /// See [`write_epoch`].
    pub fn write(&self, path: &Path, format: SimFormat) -> Result<SimTruth, SimError> {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .ok_or_else(|| {
                SimError::io(
                    "write",
                    path,
                    io::Error::new(io::ErrorKind::InvalidInput, "the path has no file name"),
                )
            })?;
        let partial = path.with_file_name(format!(".{name}.partial"));
        let written = match format {
            SimFormat::Las => write_las(self, &partial, path, false),
            SimFormat::Laz => write_las(self, &partial, path, true),
            SimFormat::E57 | SimFormat::Ply | SimFormat::Xyz | SimFormat::Pts | SimFormat::Ptx => {
                write_stream(self, &partial, path, format)
            }
        };
        let written = match written {
            Ok(w) => w,
            Err(e) => {
                let _ = std::fs::remove_file(&partial);
                return Err(e);
            }
        };
        let mut truth = self.truth();
        truth.file = Some(name);
        truth.format = Some(format);
        truth.counts = Some(written.counts);
        truth.bounds_min = Some(written.bounds_min);
        truth.bounds_max = Some(written.bounds_max);

        let tpath = truth_path(path);
        let tname = tpath
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let tpartial = tpath.with_file_name(format!(".{tname}.partial"));
        let result = (|| {
            let json = serde_json::to_string_pretty(&truth).map_err(|error| SimError::Json {
                path: tpath.clone(),
                error,
            })?;
            std::fs::write(&tpartial, json + "\n").map_err(|e| SimError::io("write", &tpath, e))?;
            std::fs::rename(&tpartial, &tpath)
                .map_err(|e| SimError::io("rename into place", &tpath, e))?;
            std::fs::rename(&partial, path).map_err(|e| SimError::io("rename into place", path, e))
        })();
        if let Err(e) = result {
            let _ = std::fs::remove_file(&tpartial);
            let _ = std::fs::remove_file(&partial);
            return Err(e);
        }
        Ok(truth)
    }
}

/// Point format 6 record: x, y, z (i32), intensity (u16), returns, flags, class, user data,
/// scan angle (i16), point source id (u16), GPS time (f64): 30 bytes (LAS 1.4 specification).
const FORMAT6_LEN: usize = 30;

/// LAS 1.4 point format 6 (GPS time, no colour), 0.1 mm scale, offsets at the whole metre below
/// the surface's lowest corner, adjusted standard GPS time. `compressed` writes LAZ.
/// `file` is the (temporary) file written; errors name `path`, the file the user asked for.
fn write_las(
    sim: &Simulation,
    file: &Path,
    path: &Path,
    compressed: bool,
) -> Result<Written, SimError> {
    let inner = &*sim.inner;
    let spec = &inner.spec;
    let started = Instant::now();

    let mut offset = [f64::MAX; 3];
    for (cu, cv) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)] {
        let p = inner
            .frame
            .to_world([cu * spec.size_m[0], cv * spec.size_m[1], 0.0]);
        for k in 0..3 {
            offset[k] = offset[k].min(p[k]);
        }
    }
    let offset = offset.map(f64::floor);

    let mut builder = las::Builder::default();
    builder.version = las::Version::new(1, 4);
    let mut point_format = las::point::Format::new(6).map_err(|e| SimError::las(path, e))?;
    point_format.is_compressed = compressed;
    builder.point_format = point_format;
    builder.gps_time_type = las::GpsTimeType::Standard;
    builder.transforms = las::Vector {
        x: las::Transform {
            scale: LAS_SCALE_M,
            offset: offset[0],
        },
        y: las::Transform {
            scale: LAS_SCALE_M,
            offset: offset[1],
        },
        z: las::Transform {
            scale: LAS_SCALE_M,
            offset: offset[2],
        },
    };
    builder.system_identifier = "damwatch simulate".into();
    builder.generating_software = format!("damwatch {}", env!("CARGO_PKG_VERSION"));
    builder.date = Some(spec.acquired_at.date_naive());
    let header = builder.into_header().map_err(|e| SimError::las(path, e))?;

    let file = std::fs::File::create(file).map_err(|e| SimError::io("write", path, e))?;
    let failed = Arc::new(AtomicBool::new(false));
    let sink = Sink {
        inner: BufWriter::with_capacity(1 << 20, file),
        error: None,
        failed: Arc::clone(&failed),
    };
    let mut writer = las::Writer::new(sink, header).map_err(|e| SimError::las(path, e))?;
    let mut data = las::PointDataBuilder::new()
        .for_header(writer.header())
        .build();
    if data.record_len() != FORMAT6_LEN {
        return Err(SimError::Spec(format!(
            "point format 6 records are {} bytes in this las version, expected {FORMAT6_LEN}",
            data.record_len()
        )));
    }

    // Fixed fields of every record: return 1 of 1, class 1 (unclassified: a scanner does not
    // know what it hit), GPS time of the acquisition.
    let mut template = [0u8; FORMAT6_LEN];
    template[14] = 0x11;
    template[16] = 1;
    template[22..30].copy_from_slice(&inner.gps_time.to_le_bytes());

    // Slabs of whole tiles, generated in parallel (tiles are independent streams) and written in
    // tile order, so the file does not depend on the thread count.
    let tiles_per_row = inner.tiles_per_row();
    let n_tiles = inner.n_v.saturating_mul(tiles_per_row);
    let tiles_per_slab = (WRITE_SLAB_POINTS as u64 / TILE_POINTS).max(1);
    let encode_tile = |t: u64| -> Result<(Vec<u8>, PointCounts), SimError> {
        let (row, tile) = (t / tiles_per_row, t % tiles_per_row);
        let c0 = tile * TILE_POINTS;
        let c1 = (c0 + TILE_POINTS).min(inner.n_u);
        let mut rng = tile_rng(spec.seed, row, tile);
        let mut bytes = Vec::with_capacity((c1 - c0) as usize * FORMAT6_LEN);
        let mut counts = PointCounts::default();
        for col in c0..c1 {
            let Some(s) = inner.sample(&mut rng, row, col) else {
                continue;
            };
            let mut rec = template;
            for k in 0..3 {
                let q = ((s.xyz[k] - offset[k]) / LAS_SCALE_M).round();
                if !(q >= f64::from(i32::MIN) && q <= f64::from(i32::MAX)) {
                    return Err(SimError::Spec(format!(
                        "point ({:.4}, {:.4}, {:.4}) lies beyond what 0.1 mm LAS integers can \
                         hold around the offset ({}, {}, {})",
                        s.xyz[0], s.xyz[1], s.xyz[2], offset[0], offset[1], offset[2]
                    )));
                }
                rec[4 * k..4 * k + 4].copy_from_slice(&(q as i32).to_le_bytes());
            }
            bytes.extend_from_slice(&rec);
            counts.add(s.kind);
        }
        Ok((bytes, counts))
    };

    let mut counts = PointCounts::default();
    let mut slab: Vec<u8> =
        Vec::with_capacity((tiles_per_slab * TILE_POINTS) as usize * FORMAT6_LEN);
    let mut failure: Option<SimError> = None;
    let mut first = 0u64;
    'slabs: while first < n_tiles {
        let last = (first + tiles_per_slab).min(n_tiles);
        let parts: Vec<Result<(Vec<u8>, PointCounts), SimError>> =
            (first..last).into_par_iter().map(encode_tile).collect();
        first = last;
        slab.clear();
        for part in parts {
            match part {
                Ok((bytes, c)) => {
                    slab.extend_from_slice(&bytes);
                    counts.merge(&c);
                }
                Err(e) => {
                    failure = Some(e);
                    break 'slabs;
                }
            }
        }
        if slab.is_empty() {
            continue;
        }
        let n = slab.len() / FORMAT6_LEN;
        data.resize_for(n).copy_from_slice(&slab);
        if let Err(e) = writer.write_points(&data) {
            failure = Some(SimError::las(path, e));
            break;
        }
        if failed.load(Ordering::Relaxed) {
            // The disk refused a write: stop generating, report it below.
            break;
        }
    }
    let closed = writer.close();
    let bounds = writer.header().bounds();
    let sink = match writer.into_inner() {
        Ok(s) => s,
        Err(e) => {
            // into_inner only fails if closing did, which the Sink rules out; nothing to recover.
            return Err(failure.unwrap_or_else(|| SimError::las(path, e)));
        }
    };
    let Sink {
        inner: buf, error, ..
    } = sink;
    if let Some(e) = failure {
        return Err(e);
    }
    if let Some(e) = error {
        return Err(SimError::io("write", path, e));
    }
    closed.map_err(|e| SimError::las(path, e))?;
    let file = buf
        .into_inner()
        .map_err(|e| SimError::io("write", path, e.into_error()))?;
    file.sync_all()
        .map_err(|e| SimError::io("write", path, e))?;

    let secs = started.elapsed().as_secs_f64();
    tracing::debug!(
        path = %path.display(),
        points = counts.total,
        seconds = secs,
        points_per_s = counts.total as f64 / secs.max(1e-9),
        "simulated epoch written"
    );
    Ok(Written {
        counts,
        bounds_min: [bounds.min.x, bounds.min.y, bounds.min.z],
        bounds_max: [bounds.max.x, bounds.max.y, bounds.max.z],
    })
}

/// Writes the formats whose writers take a stream of world points (all but LAS/LAZ): the
/// samples are generated in order on one thread, counted by kind and bounded on their way into
/// the writer, so nothing holds the epoch. E57 and PTX get the points relative to the scanner
/// with its position as the pose ([`WriterScan::from_world`]); E57 also the acquisition time.
/// `file` is the (temporary) file written; errors name `path`, the file the user asked for.
fn write_stream(
    sim: &Simulation,
    file: &Path,
    path: &Path,
    format: SimFormat,
) -> Result<Written, SimError> {
    let started = Instant::now();
    let spec = &sim.inner.spec;
    let mut counts = PointCounts::default();
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    // The bounds of what the file stores: the text formats round to TEXT_DECIMALS (the others
    // store f64, or 1 µm around the scanner for PTX, which the bounds do not resolve).
    let text = matches!(format, SimFormat::Xyz | SimFormat::Pts);
    let scale = 10f64.powi(TEXT_DECIMALS as i32);
    let points = sim.samples().map(|s| {
        counts.add(s.kind);
        for k in 0..3 {
            let x = if text {
                (s.xyz[k] * scale).round() / scale
            } else {
                s.xyz[k]
            };
            lo[k] = lo[k].min(x);
            hi[k] = hi[k].max(x);
        }
        s.xyz
    });
    let fail = |message: String| SimError::Write {
        path: path.to_path_buf(),
        message,
    };
    let origin = sim.scanner();
    let n = match format {
        SimFormat::E57 => {
            let mut scan = WriterScan::from_world(points, origin);
            scan.acquired_at = Some(spec.acquired_at);
            e57::write(file, [scan]).map_err(|e| fail(e.to_string()))?
        }
        SimFormat::Ptx => ptx::write(file, [WriterScan::from_world(points, origin)])
            .map_err(|e| fail(e.to_string()))?,
        SimFormat::Ply => ply::write(file, points, true).map_err(|e| fail(e.to_string()))?,
        SimFormat::Xyz => ascii::write(file, points, Separator::Space, TEXT_DECIMALS)
            .map_err(|e| fail(e.to_string()))?,
        SimFormat::Pts => {
            pts::write(file, points, TEXT_DECIMALS).map_err(|e| fail(e.to_string()))?
        }
        SimFormat::Las | SimFormat::Laz => {
            return Err(fail(format!("{format} is written by the LAS writer")));
        }
    };
    if n != counts.total {
        return Err(fail(format!(
            "the writer reports {n} points, the simulation generated {}",
            counts.total
        )));
    }
    if counts.total == 0 {
        // No point, no extent: report the surface's corner rather than infinities.
        let o = spec.origin;
        (lo, hi) = (o, o);
    }
    let secs = started.elapsed().as_secs_f64();
    tracing::debug!(
        path = %path.display(),
        format = format.name(),
        points = counts.total,
        seconds = secs,
        points_per_s = counts.total as f64 / secs.max(1e-9),
        "simulated epoch written"
    );
    Ok(Written {
        counts,
        bounds_min: lo,
        bounds_max: hi,
    })
}

// ---------------------------------------------------------------------------------------------
// Command line
// ---------------------------------------------------------------------------------------------

/// A pair of positive metres `AxB` (or `A` for `A×A`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pair(pub [f64; 2]);

impl std::str::FromStr for Pair {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        crate::analyze::parse_positive_pair(s, "must be positive metres").map(Pair)
    }
}

/// A world point `X,Y,Z`, metres (negative values allowed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Xyz(pub [f64; 3]);

impl std::str::FromStr for Xyz {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let parts: Vec<&str> = s.split(',').collect();
        if parts.len() != 3 {
            return Err(format!("expected X,Y,Z in metres, got {s:?}"));
        }
        let mut v = [0.0; 3];
        for (k, p) in parts.iter().enumerate() {
            v[k] = parse_finite(p)?;
        }
        Ok(Xyz(v))
    }
}

fn parse_finite(t: &str) -> Result<f64, String> {
    let v: f64 = t
        .trim()
        .parse()
        .map_err(|_| format!("{:?} is not a number", t.trim()))?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("{:?} is not finite", t.trim()))
    }
}

fn parse_rect(s: &str) -> Result<Rect, String> {
    let parts: Vec<&str> = s.split(',').collect();
    if parts.len() != 4 {
        return Err(format!("expected U0,V0,U1,V1 in metres, got {s:?}"));
    }
    let mut v = [0.0; 4];
    for (k, p) in parts.iter().enumerate() {
        v[k] = parse_finite(p)?;
    }
    let r = Rect {
        u0: v[0],
        v0: v[1],
        u1: v[2],
        v1: v[3],
    };
    if !(r.u1 > r.u0 && r.v1 > r.v0) {
        return Err(format!("{s:?}: need U0 < U1 and V0 < V1"));
    }
    Ok(r)
}

/// A rectangle `U0,V0,U1,V1` in surface coordinates, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RectArg(pub Rect);

impl std::str::FromStr for RectArg {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        parse_rect(s).map(RectArg)
    }
}

/// A vegetated patch `U0,V0,U1,V1[:FRACTION]` (fraction default 0.5).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VegetationArg(pub Vegetation);

impl std::str::FromStr for VegetationArg {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (r, f) = match s.split_once(':') {
            Some((r, f)) => (r, parse_finite(f)?),
            None => (s, 0.5),
        };
        if !(0.0..=1.0).contains(&f) {
            return Err(format!("vegetation fraction must be within 0–1, got {f}"));
        }
        Ok(VegetationArg(Vegetation {
            rect: parse_rect(r)?,
            fraction: f,
        }))
    }
}

/// Which axis a tilt is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TiltAxis {
    /// About u (`tilt_u_gon`).
    U,
    /// About v (`tilt_v_gon`).
    V,
}

/// A tilt `FIELD:u|v:GON`.
#[derive(Debug, Clone, PartialEq)]
pub struct TiltArg {
    /// Field id.
    pub field: String,
    /// Axis.
    pub axis: TiltAxis,
    /// Tilt, gon.
    pub gon: f64,
}

impl std::str::FromStr for TiltArg {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let parts: Vec<&str> = s.split(':').collect();
        let [field, axis, gon] = parts.as_slice() else {
            return Err(format!(
                "expected FIELD:u|v:GON, e.g. 002_005:u:0.05, got {s:?}"
            ));
        };
        let axis = match axis.trim() {
            "u" | "U" => TiltAxis::U,
            "v" | "V" => TiltAxis::V,
            a => return Err(format!("tilt axis must be u or v, got {a:?}")),
        };
        Ok(TiltArg {
            field: parse_field_id(field)?,
            axis,
            gon: parse_finite(gon)?,
        })
    }
}

/// A value for one field `FIELD:METRES`.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldValue {
    /// Field id.
    pub field: String,
    /// Value, metres.
    pub metres: f64,
}

impl std::str::FromStr for FieldValue {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let Some((field, m)) = s.split_once(':') else {
            return Err(format!(
                "expected FIELD:METRES, e.g. 001_003:0.01, got {s:?}"
            ));
        };
        Ok(FieldValue {
            field: parse_field_id(field)?,
            metres: parse_finite(m)?,
        })
    }
}

fn parse_field_id(s: &str) -> Result<String, String> {
    let s = s.trim();
    let ok = s.len() == 7
        && s.as_bytes()[3] == b'_'
        && s.bytes()
            .enumerate()
            .all(|(i, b)| i == 3 || b.is_ascii_digit());
    if ok {
        Ok(s.to_string())
    } else {
        Err(format!(
            "field id must be RRR_CCC (row along v from the bottom, column along u, zero-based), got {s:?}"
        ))
    }
}

fn parse_time(s: &str) -> Result<DateTime<Utc>, String> {
    DateTime::parse_from_rfc3339(s.trim())
        .map(|t| t.with_timezone(&Utc))
        .map_err(|e| format!("{s:?} is not an RFC 3339 time (e.g. 2025-06-01T10:00:00Z): {e}"))
}

/// `damwatch simulate` options. With `--spec`, the file gives the starting spec and every other
/// option given overrides (or, for the repeatable ones, adds to) it.
#[derive(Debug, Clone, clap::Args)]
#[command(after_help = "\
Examples:
  damwatch simulate --size 40x20 --spacing 0.02 --out ref.las
  damwatch simulate --size 40x20 --spacing 0.02 --seed 2 --acquired-at 2025-06-01T10:00:00Z \\
      --tilt 003_010:u:0.05 --offset 001_004:0.01 --bulge 005_002:0.02 --out cur.laz
  damwatch simulate --kind slope --slope 30 --azimuth 135 --size 20x6 --field-size 1 \\
      --vegetation 2,1,6,3:0.3 --birds 0.001 --out slope.laz
  damwatch simulate --origin=-120.5,-40,12 --hole 4,2,6,4 --out wall.las
  damwatch simulate --spec epoch.json --seed 7 --out e7.las
  damwatch simulate --size 40x20 --scanner 500020,5599980,105 --out ref.e57

Formats (from the extension of --out, or --format): las, laz (LAS 1.4, 0.1 mm integers);
e57 (f64, scanner-local with the scanner position as pose, acquisition time); ply (binary
little-endian, double x y z); xyz (ASCII x y z, 4 decimals = 0.1 mm); pts (count line, then
x y z, 4 decimals); ptx (one scan with the scanner position in its header, local x y z, 6
decimals). E57 and PTX carry the scanner, so `damwatch analyze` can orient the frame toward it
without --outward.

The truth (spec, frame axes, and every field's true tilt/offset/bulge) is written beside the
file: ref.las -> ref.truth.json. Field ids are RRR_CCC: row along v (up the surface) from the
bottom, column along u (along the structure, left to right seen from the front), zero-based.
Tilt signs follow damwatch analyze: u positive = the upper part moved outward.")]
pub struct SimulateArgs {
    /// Output file (.las, .laz, .e57, .ply, .xyz, .pts or .ptx); the truth goes beside it as
    /// `STEM.truth.json`.
    #[arg(long, required_unless_present = "print_spec")]
    pub out: Option<PathBuf>,
    /// Output format [default: from the extension of --out].
    #[arg(long, value_enum)]
    pub format: Option<SimFormat>,
    /// Read the whole spec from a JSON file (a SimSpec; other options override it).
    #[arg(long, value_name = "FILE.json")]
    pub spec: Option<PathBuf>,
    /// Print the resolved spec as JSON and write nothing.
    #[arg(long)]
    pub print_spec: bool,
    /// Wall (vertical) or slope (inclined) [default: wall].
    #[arg(long, value_enum)]
    pub kind: Option<SurfaceKind>,
    /// Surface size along u × v, metres, e.g. `40x20` [default: 20x10].
    #[arg(long, value_name = "UxV")]
    pub size: Option<Pair>,
    /// Scan spacing, metres [default: 0.02].
    #[arg(long)]
    pub spacing: Option<f64>,
    /// Jitter of the lattice points, fraction of the spacing, 0–1 [default: 0.5].
    #[arg(long)]
    pub jitter: Option<f64>,
    /// World coordinates of the bottom-left corner, `X,Y,Z` metres
    /// [default: 500000,5600000,100].
    #[arg(long, allow_hyphen_values = true, value_name = "X,Y,Z")]
    pub origin: Option<Xyz>,
    /// Azimuth of the outward normal, degrees from north clockwise [default: 0].
    #[arg(long, allow_hyphen_values = true, value_name = "DEG")]
    pub azimuth: Option<f64>,
    /// Inclination of a slope from horizontal, degrees [default: 30].
    #[arg(long, value_name = "DEG")]
    pub slope: Option<f64>,
    /// Noise along the normal (1σ), metres [default: 0.003].
    #[arg(long, value_name = "METRES")]
    pub noise: Option<f64>,
    /// Share of points that are birds, 0.5–5 m in front of the surface, e.g. 0.001 [default: 0].
    #[arg(long, value_name = "FRACTION")]
    pub birds: Option<f64>,
    /// Vegetated patch `U0,V0,U1,V1[:FRACTION]` (fraction of its points on plants, default 0.5).
    /// Repeatable.
    #[arg(long, value_name = "U0,V0,U1,V1[:F]")]
    pub vegetation: Vec<VegetationArg>,
    /// Rectangle without points (a window) `U0,V0,U1,V1`. Repeatable.
    #[arg(long, value_name = "U0,V0,U1,V1")]
    pub hole: Vec<RectArg>,
    /// Field size, metres: `2` or `2x3` (u × v) [default: 2].
    #[arg(long, value_name = "M|UxV")]
    pub field_size: Option<Pair>,
    /// Tilt of one field `FIELD:u|v:GON`, e.g. `002_005:u:0.05`. Repeatable.
    #[arg(long, allow_hyphen_values = true, value_name = "FIELD:u|v:GON")]
    pub tilt: Vec<TiltArg>,
    /// Displacement of one field along the outward normal `FIELD:METRES`. Repeatable.
    #[arg(long, allow_hyphen_values = true, value_name = "FIELD:METRES")]
    pub offset: Vec<FieldValue>,
    /// Dome of one field, peak `FIELD:METRES` at its centre. Repeatable.
    #[arg(long, allow_hyphen_values = true, value_name = "FIELD:METRES")]
    pub bulge: Vec<FieldValue>,
    /// Scanner position `X,Y,Z` [default: 20 m in front of the surface centre].
    #[arg(long, allow_hyphen_values = true, value_name = "X,Y,Z")]
    pub scanner: Option<Xyz>,
    /// Acquisition time, RFC 3339 [default: 2025-01-01T10:00:00Z].
    #[arg(long, value_parser = parse_time, value_name = "TIME")]
    pub acquired_at: Option<DateTime<Utc>>,
    /// Random seed [default: 1].
    #[arg(long)]
    pub seed: Option<u64>,
}

impl SimulateArgs {
    /// The spec these options describe (the `--spec` file, if any, overridden by the options).
    pub fn spec(&self) -> anyhow::Result<SimSpec> {
        let mut spec = match &self.spec {
            Some(p) => SimSpec::read(p)?,
            None => SimSpec::default(),
        };
        if let Some(k) = self.kind {
            spec.kind = k;
        }
        if let Some(s) = self.size {
            spec.size_m = s.0;
        }
        if let Some(s) = self.spacing {
            spec.spacing_m = s;
        }
        if let Some(j) = self.jitter {
            spec.jitter = j;
        }
        if let Some(o) = self.origin {
            spec.origin = o.0;
        }
        if let Some(a) = self.azimuth {
            spec.azimuth_deg = a;
        }
        if let Some(s) = self.slope {
            spec.slope_deg = s;
        }
        if let Some(n) = self.noise {
            spec.noise_m = n;
        }
        if let Some(b) = self.birds {
            spec.birds = b;
        }
        spec.vegetation.extend(self.vegetation.iter().map(|v| v.0));
        spec.holes.extend(self.hole.iter().map(|h| h.0));
        if let Some(f) = self.field_size {
            spec.field_size_m = f.0;
        }
        if let Some(s) = self.scanner {
            spec.scanner = Some(s.0);
        }
        if let Some(t) = self.acquired_at {
            spec.acquired_at = t;
        }
        if let Some(s) = self.seed {
            spec.seed = s;
        }
        // Each (field, component) once on the command line: a repeated one is a typo, not an
        // intention to add.
        let mut seen = std::collections::BTreeSet::new();
        let mut once = |field: &str, what: &str| -> anyhow::Result<()> {
            if seen.insert((field.to_string(), what.to_string())) {
                Ok(())
            } else {
                anyhow::bail!("{what} of field {field} is given twice")
            }
        };
        for t in &self.tilt {
            let d = spec.deformations.entry(t.field.clone()).or_default();
            match t.axis {
                TiltAxis::U => {
                    once(&t.field, "--tilt u")?;
                    d.tilt_u_gon = t.gon;
                }
                TiltAxis::V => {
                    once(&t.field, "--tilt v")?;
                    d.tilt_v_gon = t.gon;
                }
            }
        }
        for o in &self.offset {
            once(&o.field, "--offset")?;
            spec.deformations
                .entry(o.field.clone())
                .or_default()
                .offset_m = o.metres;
        }
        for b in &self.bulge {
            once(&b.field, "--bulge")?;
            spec.deformations
                .entry(b.field.clone())
                .or_default()
                .bulge_m = b.metres;
        }
        Ok(spec)
    }

    /// The output format: `--format`, else the extension of `--out`; a contradiction is an error.
    pub fn output_format(&self, out: &Path) -> anyhow::Result<SimFormat> {
        let by_ext = SimFormat::from_path(out);
        match (self.format, by_ext) {
            (Some(f), Some(e)) if f != e => anyhow::bail!(
                "--format {f} contradicts the extension of {} (a .{} file)",
                out.display(),
                e.extension()
            ),
            (Some(f), _) => Ok(f),
            (None, Some(e)) => Ok(e),
            (None, None) => anyhow::bail!(
                "cannot tell the output format from {}: use one of the extensions {} or --format",
                out.display(),
                SimFormat::ALL
                    .map(|f| format!(".{}", f.extension()))
                    .join(", ")
            ),
        }
    }
}

/// Runs `damwatch simulate`.
pub fn run(args: &SimulateArgs) -> anyhow::Result<()> {
    let spec = args.spec()?;
    let sim = spec.prepare()?;
    if args.print_spec {
        crate::print_out(&format!("{}\n", serde_json::to_string_pretty(sim.spec())?))?;
        return Ok(());
    }
    let Some(out) = &args.out else {
        anyhow::bail!("--out is required");
    };
    let format = args.output_format(out)?;
    let started = Instant::now();
    let truth = sim.write(out, format)?;
    let secs = started.elapsed().as_secs_f64();
    let counts = truth.counts.unwrap_or_default();
    crate::print_out(&format!(
        "wrote {} points ({} surface, {} vegetation, {} birds) to {} in {:.2} s ({:.1} M points/s); truth in {}\n",
        counts.total,
        counts.surface,
        counts.vegetation,
        counts.birds,
        out.display(),
        secs,
        counts.total as f64 / secs.max(1e-9) / 1e6,
        truth_path(out).display()
    ))?;
    Ok(())
}
