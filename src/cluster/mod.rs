//! The cluster algorithm (ALGORITHM.md): points in, per-field plane fits and comparisons out.
//!
//! Two steps, both pure and synchronous (no files beyond the point sources handed in, no SQL, no
//! async runtime):
//! - [`fit_epoch`]: one epoch's points, the frozen [`Frame`] and the [`Layout`] in; an
//!   [`EpochFit`] (one [`FieldFit`] per field) out;
//! - [`compare::compare`]: a reference and a current [`EpochFit`] in; a [`Comparison`] (one
//!   [`FieldComparison`] per field) out.
//!
//! [`frame::build_frame`] fixes the structure frame from the reference epoch once.

pub mod c2c;
pub mod compare;
pub mod fit;
pub mod frame;
pub mod grid;
pub mod locate;
pub mod moments;
pub mod pass;
pub mod sor;

pub use compare::{CompareParams, Comparison, FieldComparison, Surface, compare};
pub use fit::{EpochFit, FieldFit, FieldStatus, FitParams, OlsPlane, fit_epoch};
pub use frame::{Frame, Orientation, build_frame};
pub use grid::{FieldDef, Grid, Layout, Rect};

/// Radians to gon (400 gon per full circle).
pub const GON_PER_RAD: f64 = 200.0 / std::f64::consts::PI;

/// Why the algorithm could not run at all (per-field problems are statuses, not errors).
#[derive(Debug, thiserror::Error)]
pub enum ClusterError {
    /// Reading points failed.
    #[error(transparent)]
    Cloud(#[from] crate::cloud::CloudError),
    /// The reference has too few points, or they do not span a surface.
    #[error("cannot build the structure frame: {0}")]
    Frame(String),
    /// The layout or parameters are unusable.
    #[error("invalid parameters: {0}")]
    Params(String),
}

impl ClusterError {
    /// True when the machine failed, not the epoch (see [`crate::cloud::CloudError::is_system`]).
    pub fn is_system(&self) -> bool {
        matches!(self, ClusterError::Cloud(e) if e.is_system())
    }

    /// See [`crate::cloud::CloudError::os_error`].
    pub fn os_error(&self) -> Option<&std::io::Error> {
        match self {
            ClusterError::Cloud(e) => e.os_error(),
            _ => None,
        }
    }
}
