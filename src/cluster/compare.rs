//! Steps 6–8: per-field comparison of a current epoch with the reference.
//!
//! In: two [`EpochFit`]s made in the same frame and grid, and [`CompareParams`]. Out: a
//! [`Comparison`] with one [`FieldComparison`] per field: the angle between the normals, the
//! centroid distance, change N, the signed offset along the normal, the two tilt components, their
//! uncertainty, a joint significance test and the plausibility checks.
//!
//! ## Uncertainty and level of detection
//! Each epoch's field carries the OLS plane `w = a·u + b·v + c` (frame axes, centred on the field
//! centre) and its sandwich covariance. The difference d = (Δa, Δb, Δc) has covariance
//! C = C_ref + C_cur + diag(σ_reg,ang², σ_reg,ang², σ_reg,lin²): the registration error is added
//! in quadrature, as an independent error source. `significant` is the joint test
//! χ² = dᵀC⁻¹d > 7.815 (95 % point of χ² with 3 degrees of freedom).
//!
//! The 95 % level of detection of change N is `1.96 · sqrt(D²·(C_aa + C_bb) + C_cc)`, the 1.96
//! applied to the whole combined σ, registration included (as M3C2 applies 1.96 to its
//! registration term; unlike M3C2 we add registration in quadrature, not linearly). On earth
//! surfaces change N contains the mean RMS by definition (Eq. 3.2), so their level of detection
//! adds it too: an unchanged earth field's change N is that mean RMS, not zero.

use super::GON_PER_RAD;
use super::c2c::C2c;
use super::fit::{EpochFit, FieldFit, FieldStatus};

/// A per-field comparison quantity that rules and trends follow (one list for both).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum Metric {
    /// Change N, metres (a magnitude).
    ChangeN,
    /// Angle between the normals, gon (a magnitude).
    Angle,
    /// Offset along the reference normal, metres (signed: rules compare |offset|).
    Offset,
    /// Tilt about u, gon (signed: rules compare |tilt|).
    TiltU,
    /// Tilt about v, gon (signed: rules compare |tilt|).
    TiltV,
}

impl Metric {
    /// Every metric, in display and stored order.
    pub const ALL: [Metric; 5] = [
        Metric::ChangeN,
        Metric::Angle,
        Metric::Offset,
        Metric::TiltU,
        Metric::TiltV,
    ];

    /// The name in the config, the database and JSON: `change_n`, `angle`, `offset`,
    /// `tilt_u`, `tilt_v`.
    pub fn name(self) -> &'static str {
        match self {
            Metric::ChangeN => "change_n",
            Metric::Angle => "angle",
            Metric::Offset => "offset",
            Metric::TiltU => "tilt_u",
            Metric::TiltV => "tilt_v",
        }
    }

    /// Parses a name.
    pub fn parse(s: &str) -> Option<Metric> {
        Metric::ALL.into_iter().find(|m| m.name() == s)
    }

    /// True for metrics with a sign (offset and tilts): rules compare their magnitude.
    pub fn signed(self) -> bool {
        matches!(self, Metric::Offset | Metric::TiltU | Metric::TiltV)
    }

    /// Unit of the value (trend slopes are this per year): `m` or `gon`.
    pub fn unit(self) -> &'static str {
        match self {
            Metric::ChangeN | Metric::Offset => "m",
            Metric::Angle | Metric::TiltU | Metric::TiltV => "gon",
        }
    }

    /// The metric's (signed) value in a comparison; NaN where it was not computed.
    pub fn of(self, c: &FieldComparison) -> f64 {
        match self {
            Metric::ChangeN => c.change_n_m,
            Metric::Angle => c.angle_gon,
            Metric::Offset => c.offset_m,
            Metric::TiltU => c.tilt_u_gon,
            Metric::TiltV => c.tilt_v_gon,
        }
    }
}

impl std::str::FromStr for Metric {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Metric::parse(s).ok_or_else(|| {
            format!("unknown metric {s:?}: use change_n, angle, offset, tilt_u or tilt_v")
        })
    }
}

impl std::fmt::Display for Metric {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Surface type: selects the change-N formula.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Surface {
    /// Concrete and masonry: `change_N = D·tan α + s` (Eq. 3.4).
    Concrete,
    /// Earth and vegetated surfaces: `change_N = D·tan α + s + (RMS_ref + RMS_cur)/2` (Eq. 3.2).
    Earth,
}

impl std::str::FromStr for Surface {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "concrete" => Ok(Surface::Concrete),
            "earth" => Ok(Surface::Earth),
            other => Err(format!("unknown surface {other:?}: use concrete or earth")),
        }
    }
}

/// Parameters of steps 6–8.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CompareParams {
    /// Which change-N formula.
    pub surface: Surface,
    /// Registration error between epochs, angular, gon (1σ).
    pub registration_angular_gon: f64,
    /// Registration error between epochs, linear, metres (1σ).
    pub registration_linear_m: f64,
    /// Plausibility limit on change N, metres.
    pub change_max_m: f64,
}

impl Default for CompareParams {
    fn default() -> Self {
        Self {
            surface: Surface::Concrete,
            registration_angular_gon: 0.0,
            registration_linear_m: 0.0,
            change_max_m: 1.0,
        }
    }
}

/// 95 % point of χ² with 3 degrees of freedom.
pub const CHI2_3_95: f64 = 7.814_727_903_251_178;

/// One field, current versus reference.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FieldComparison {
    /// Field id.
    pub id: String,
    /// `ok`, `high_rms` (usable, flagged), or why no comparison was possible.
    pub status: FieldStatus,
    /// Why the status is not `ok`.
    pub reason: String,
    /// Angle between the normals, gon (atan2 form).
    pub angle_gon: f64,
    /// Rotation of the normal about u, gon (positive: the upper part moved outward).
    pub tilt_u_gon: f64,
    /// Rotation of the normal about v, gon (right-handed about v).
    pub tilt_v_gon: f64,
    /// Distance between the centroids, metres (the paper's s).
    pub centroid_distance_m: f64,
    /// Displacement along the reference normal, metres (positive outward).
    pub offset_m: f64,
    /// Change N, metres (Eq. 3.2 or 3.4 by surface type).
    pub change_n_m: f64,
    /// Diagonal of the field rectangle, metres (the paper's D).
    pub diagonal_m: f64,
    /// 1σ of the tilt about u, gon (both epochs and registration).
    pub sigma_tilt_u_gon: f64,
    /// 1σ of the tilt about v, gon.
    pub sigma_tilt_v_gon: f64,
    /// 1σ of the offset at the field centre, metres.
    pub sigma_offset_m: f64,
    /// 95 % level of detection of change N, metres (see the module doc).
    pub lod95_change_n_m: f64,
    /// χ² of the joint test of (Δa, Δb, Δc).
    pub chi2: f64,
    /// χ² over its 95 % point: the change is significant.
    pub significant: bool,
    /// Cloud-to-cloud detail, where it ran.
    pub c2c: Option<C2c>,
}

impl FieldComparison {
    /// A comparison with nothing computed yet: every number NaN, not significant, no C2C.
    pub fn empty(id: String, status: FieldStatus, reason: String, diagonal_m: f64) -> Self {
        Self {
            id,
            status,
            reason,
            angle_gon: f64::NAN,
            tilt_u_gon: f64::NAN,
            tilt_v_gon: f64::NAN,
            centroid_distance_m: f64::NAN,
            offset_m: f64::NAN,
            change_n_m: f64::NAN,
            diagonal_m,
            sigma_tilt_u_gon: f64::NAN,
            sigma_tilt_v_gon: f64::NAN,
            sigma_offset_m: f64::NAN,
            lod95_change_n_m: f64::NAN,
            chi2: f64::NAN,
            significant: false,
            c2c: None,
        }
    }
}

/// A current epoch versus the reference, field by field.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Comparison {
    /// Parameters used.
    pub params: CompareParams,
    /// One entry per field, in grid order.
    pub fields: Vec<FieldComparison>,
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Angle between two unit vectors, radians, by atan2 (accurate for tiny angles).
pub fn angle_rad(a: [f64; 3], b: [f64; 3]) -> f64 {
    norm(cross(a, b)).atan2(dot(a, b))
}

/// Compares one field. `diagonal_m` is the field rectangle's diagonal.
pub fn compare_field(
    r: &FieldFit,
    c: &FieldFit,
    diagonal_m: f64,
    params: &CompareParams,
) -> FieldComparison {
    let mut out = FieldComparison::empty(r.id.clone(), FieldStatus::Ok, String::new(), diagonal_m);
    if !r.status.usable() || !c.status.usable() {
        // The worse of the two explains it; the reference's problem first.
        let (side, f) = if !r.status.usable() {
            ("reference", r)
        } else {
            ("current", c)
        };
        out.status = f.status;
        out.reason = format!("{side}: {}", f.reason);
        return out;
    }
    let alpha = angle_rad(r.normal_frame, c.normal_frame);
    let d = sub(c.centroid_frame, r.centroid_frame);
    let s = norm(d);
    let mut change = diagonal_m * alpha.tan() + s;
    if params.surface == Surface::Earth {
        change += (r.rms_m + c.rms_m) / 2.0;
    }
    out.angle_gon = alpha * GON_PER_RAD;
    out.centroid_distance_m = s;
    out.offset_m = dot(r.normal_frame, d);
    out.change_n_m = change;
    // Tilt about u: rotation in the v–w plane; about v: in the w–u plane (right-handed).
    let tu = |n: [f64; 3]| (-n[1]).atan2(n[2]);
    let tv = |n: [f64; 3]| n[0].atan2(n[2]);
    out.tilt_u_gon = (tu(c.normal_frame) - tu(r.normal_frame)) * GON_PER_RAD;
    out.tilt_v_gon = (tv(c.normal_frame) - tv(r.normal_frame)) * GON_PER_RAD;

    // Uncertainty: OLS parameter differences and their combined covariance.
    let ra = params.registration_angular_gon / GON_PER_RAD;
    let rl = params.registration_linear_m;
    let mut cm = nalgebra::Matrix3::<f64>::zeros();
    for i in 0..3 {
        for j in 0..3 {
            cm[(i, j)] = r.ols.cov[i][j] + c.ols.cov[i][j];
        }
    }
    cm[(0, 0)] += ra * ra;
    cm[(1, 1)] += ra * ra;
    cm[(2, 2)] += rl * rl;
    let dv = nalgebra::Vector3::new(c.ols.a - r.ols.a, c.ols.b - r.ols.b, c.ols.c - r.ols.c);
    out.sigma_tilt_v_gon = cm[(0, 0)].sqrt() * GON_PER_RAD;
    out.sigma_tilt_u_gon = cm[(1, 1)].sqrt() * GON_PER_RAD;
    out.sigma_offset_m = cm[(2, 2)].sqrt();
    let mut lod = 1.96 * (diagonal_m * diagonal_m * (cm[(0, 0)] + cm[(1, 1)]) + cm[(2, 2)]).sqrt();
    if params.surface == Surface::Earth {
        lod += (r.rms_m + c.rms_m) / 2.0;
    }
    out.lod95_change_n_m = lod;
    out.chi2 = match cm.try_inverse() {
        Some(inv) => (dv.transpose() * inv * dv)[(0, 0)],
        None => f64::NAN,
    };
    out.significant = out.chi2 > CHI2_3_95;

    // Step 8: plausibility.
    let mut bad = Vec::new();
    for (side, f) in [("reference", r), ("current", c)] {
        let len = norm(f.normal);
        if (len - 1.0).abs() >= 1e-9 {
            bad.push(format!("{side} normal has length {len:.12}"));
        }
    }
    if out.angle_gon > 100.0 {
        bad.push(format!("angle {:.3} gon > 100 gon", out.angle_gon));
    }
    if change.is_nan() || change > params.change_max_m {
        bad.push(format!(
            "change N {:.3} m > change_max {:.3} m",
            change, params.change_max_m
        ));
    }
    if s.is_nan() || s > diagonal_m / 2.0 {
        bad.push(format!(
            "centroid distance {s:.3} m > D/2 = {:.3} m (differing coverage?)",
            diagonal_m / 2.0
        ));
    }
    if !bad.is_empty() {
        out.status = FieldStatus::Error;
        out.reason = bad.join("; ");
        out.significant = false;
    } else if r.status == FieldStatus::HighRms || c.status == FieldStatus::HighRms {
        out.status = FieldStatus::HighRms;
        let (side, f) = if r.status == FieldStatus::HighRms {
            ("reference", r)
        } else {
            ("current", c)
        };
        out.reason = format!("{side}: {}", f.reason);
    }
    out
}

/// Compares every field of `current` with `reference`.
pub fn compare(reference: &EpochFit, current: &EpochFit, params: &CompareParams) -> Comparison {
    let fields = reference
        .fields
        .iter()
        .zip(&current.fields)
        .zip(&reference.grid.fields)
        .map(|((r, c), def)| compare_field(r, c, def.rect.diagonal(), params))
        .collect();
    Comparison {
        params: params.clone(),
        fields,
    }
}
