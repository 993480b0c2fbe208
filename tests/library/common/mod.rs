//! A small synthetic-surface generator shared by the core tests: a plane in a local frame
//! (u along, v up, w out), regular lattice with jitter, Gaussian noise along w, optional outliers,
//! per-field tilts/offsets/bulges, mapped to world coordinates. Deliberately independent of
//! `damwatch simulate`, so the core is checked against a second implementation of the geometry.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

/// One field's deformation, in the test's local frame.
#[derive(Debug, Clone, Copy, Default)]
pub struct Deform {
    /// Rotation about u through the field centre, radians (w += (v − vc)·tan θ).
    pub tilt_u: f64,
    /// Rotation about v, radians (w −= (u − uc)·tan φ).
    pub tilt_v: f64,
    /// Shift along w, metres.
    pub offset: f64,
    /// Peak of a cos² dome, metres.
    pub bulge: f64,
}

pub struct Surface {
    /// World position of the local (0, 0, 0).
    pub origin: [f64; 3],
    pub u: [f64; 3],
    pub v: [f64; 3],
    pub w: [f64; 3],
    pub size: [f64; 2],
    pub spacing: f64,
    pub noise: f64,
    /// Share of points thrown 2–30 cm in front of the surface (birds, leaves).
    pub outliers: f64,
    pub field: f64,
    /// (column, row) → deformation.
    pub deform: std::collections::HashMap<(usize, usize), Deform>,
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn unit(a: [f64; 3]) -> [f64; 3] {
    let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    [a[0] / n, a[1] / n, a[2] / n]
}

impl Surface {
    /// A vertical wall whose outward normal has azimuth `az_deg` (clockwise from +y).
    pub fn wall(az_deg: f64, size: [f64; 2], spacing: f64, noise: f64, field: f64) -> Self {
        let a = az_deg.to_radians();
        let w = [a.sin(), a.cos(), 0.0];
        Self::with_normal(w, size, spacing, noise, field)
    }

    /// A surface with outward normal `w`, axes as damwatch's frame builds them.
    pub fn with_normal(w: [f64; 3], size: [f64; 2], spacing: f64, noise: f64, field: f64) -> Self {
        let w = unit(w);
        let u = unit(cross([0.0, 0.0, 1.0], w));
        let v = cross(w, u);
        Self {
            origin: [1000.0, 2000.0, 100.0],
            u,
            v,
            w,
            size,
            spacing,
            noise,
            outliers: 0.0,
            field,
            deform: Default::default(),
        }
    }

    pub fn to_world(&self, q: [f64; 3]) -> [f64; 3] {
        let mut p = self.origin;
        for k in 0..3 {
            p[k] += q[0] * self.u[k] + q[1] * self.v[k] + q[2] * self.w[k];
        }
        p
    }

    /// Deformation of the surface at (u, v), metres along w.
    pub fn displacement(&self, u: f64, v: f64) -> f64 {
        let c = ((u / self.field) as usize, (v / self.field) as usize);
        let Some(d) = self.deform.get(&c) else {
            return 0.0;
        };
        let uc = (c.0 as f64 + 0.5) * self.field;
        let vc = (c.1 as f64 + 0.5) * self.field;
        let bell = (std::f64::consts::PI * (u - uc) / self.field).cos().powi(2)
            * (std::f64::consts::PI * (v - vc) / self.field).cos().powi(2);
        (v - vc) * d.tilt_u.tan() - (u - uc) * d.tilt_v.tan() + d.offset + d.bulge * bell
    }

    /// Points of one epoch. Lattice nodes are jittered by up to ±40 % of the spacing, so two
    /// epochs never share points; nodes are strictly inside the extent.
    pub fn points(&self, seed: u64) -> Vec<[f64; 3]> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let noise = Normal::new(0.0, self.noise.max(1e-12)).unwrap();
        let nu = (self.size[0] / self.spacing).round() as usize;
        let nv = (self.size[1] / self.spacing).round() as usize;
        let mut out = Vec::with_capacity(nu * nv);
        for j in 0..nv {
            for i in 0..nu {
                let u = (i as f64 + 0.5 + rng.random_range(-0.4..0.4)) * self.spacing;
                let v = (j as f64 + 0.5 + rng.random_range(-0.4..0.4)) * self.spacing;
                let mut w = self.displacement(u, v) + noise.sample(&mut rng);
                if self.outliers > 0.0 && rng.random::<f64>() < self.outliers {
                    w += rng.random_range(0.02..0.30);
                }
                out.push(self.to_world([u, v, w]));
            }
        }
        out
    }
}
