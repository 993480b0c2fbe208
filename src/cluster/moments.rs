//! Streamed first and second moments of 3-D points, and the orthogonal plane fit from them.
//!
//! Points are accumulated with Welford's update and merged with the parallel formula of Chan,
//! Golub and LeVeque (1979), in coordinates the caller has already shifted to a local origin near
//! the points: squaring world coordinates such as 5 600 000 m would lose millimetres in f64.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// Count, mean and co-moment matrix (sum of outer products of deviations) of a point set.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Moments {
    /// Number of points.
    pub n: u64,
    /// Mean, metres, in the caller's local coordinates.
    pub mean: [f64; 3],
    /// Co-moments Σ (pᵢ − mean)(pᵢ − mean)ᵀ, m², row-major, symmetric.
    pub m2: [[f64; 3]; 3],
}

impl Moments {
    /// Adds one point (Welford).
    #[inline]
    pub fn push(&mut self, p: [f64; 3]) {
        self.n += 1;
        let n = self.n as f64;
        let d = [
            p[0] - self.mean[0],
            p[1] - self.mean[1],
            p[2] - self.mean[2],
        ];
        for k in 0..3 {
            self.mean[k] += d[k] / n;
        }
        // d (before) times (p − mean after): the numerically stable co-moment update.
        let e = [
            p[0] - self.mean[0],
            p[1] - self.mean[1],
            p[2] - self.mean[2],
        ];
        for i in 0..3 {
            for j in 0..3 {
                self.m2[i][j] += d[i] * e[j];
            }
        }
    }

    /// Merges another set into this one (Chan et al.).
    pub fn merge(&mut self, other: &Moments) {
        if other.n == 0 {
            return;
        }
        if self.n == 0 {
            *self = *other;
            return;
        }
        let na = self.n as f64;
        let nb = other.n as f64;
        let n = na + nb;
        let d = [
            other.mean[0] - self.mean[0],
            other.mean[1] - self.mean[1],
            other.mean[2] - self.mean[2],
        ];
        for i in 0..3 {
            for j in 0..3 {
                self.m2[i][j] += other.m2[i][j] + d[i] * d[j] * na * nb / n;
            }
        }
        for k in 0..3 {
            self.mean[k] += d[k] * nb / n;
        }
        self.n += other.n;
    }

    /// Moments of a slice of f32 points, two-pass: the exact mean first, then co-moments
    /// about it (the reference the one-pass [`Moments::of_f32_shifted`] is checked against).
    #[cfg(test)]
    pub(crate) fn of_f32(points: &[[f32; 3]]) -> Self {
        let mut s = [0.0f64; 3];
        for p in points {
            s[0] += f64::from(p[0]);
            s[1] += f64::from(p[1]);
            s[2] += f64::from(p[2]);
        }
        let n = points.len();
        if n == 0 {
            return Self::default();
        }
        let nf = n as f64;
        let mean = [s[0] / nf, s[1] / nf, s[2] / nf];
        let mut m2 = [[0.0f64; 3]; 3];
        for p in points {
            let d = [
                f64::from(p[0]) - mean[0],
                f64::from(p[1]) - mean[1],
                f64::from(p[2]) - mean[2],
            ];
            m2[0][0] += d[0] * d[0];
            m2[0][1] += d[0] * d[1];
            m2[0][2] += d[0] * d[2];
            m2[1][1] += d[1] * d[1];
            m2[1][2] += d[1] * d[2];
            m2[2][2] += d[2] * d[2];
        }
        m2[1][0] = m2[0][1];
        m2[2][0] = m2[0][2];
        m2[2][1] = m2[1][2];
        Self {
            n: n as u64,
            mean,
            m2,
        }
    }

    /// Moments of f32 points in one pass, from sums of the deviations from `shift`: Σd and
    /// Σddᵀ with d = p − shift, then co-moments Σddᵀ − (Σd)(Σd)ᵀ/n. With `shift` near the
    /// mean (the caller's previous centroid, or a point of the set) the subtraction loses
    /// nothing that matters: the spread of a field is metres in u, v and millimetres in w, so
    /// the cancelled part is of the order of the co-moments themselves, not 10¹⁰ times them as
    /// it would be for raw world coordinates.
    pub fn of_f32_shifted(points: &[[f32; 3]], shift: [f64; 3]) -> Self {
        let mut sums = ShiftedSums::new(shift);
        for p in points {
            sums.add(p);
        }
        sums.moments()
    }

    /// Moments of f64 points relative to `local` (two-pass per slice; callers merge slices).
    pub fn of_f64_relative(points: &[[f64; 3]], local: [f64; 3]) -> Self {
        let n = points.len();
        if n == 0 {
            return Self::default();
        }
        let mut s = [0.0f64; 3];
        for p in points {
            s[0] += p[0] - local[0];
            s[1] += p[1] - local[1];
            s[2] += p[2] - local[2];
        }
        let nf = n as f64;
        let mean = [s[0] / nf, s[1] / nf, s[2] / nf];
        let mut m2 = [[0.0f64; 3]; 3];
        for p in points {
            let d = [
                p[0] - local[0] - mean[0],
                p[1] - local[1] - mean[1],
                p[2] - local[2] - mean[2],
            ];
            m2[0][0] += d[0] * d[0];
            m2[0][1] += d[0] * d[1];
            m2[0][2] += d[0] * d[2];
            m2[1][1] += d[1] * d[1];
            m2[1][2] += d[1] * d[2];
            m2[2][2] += d[2] * d[2];
        }
        m2[1][0] = m2[0][1];
        m2[2][0] = m2[0][2];
        m2[2][1] = m2[1][2];
        Self {
            n: n as u64,
            mean,
            m2,
        }
    }

    /// Population covariance Σ/n, m².
    pub fn covariance(&self) -> Matrix3<f64> {
        let n = self.n.max(1) as f64;
        Matrix3::from_fn(|i, j| self.m2[i][j] / n)
    }

    /// Orthogonal (total least squares) plane through the points, or `None` with fewer than three
    /// points or a degenerate spread.
    pub fn plane(&self) -> Option<PlaneFit> {
        if self.n < 3 {
            return None;
        }
        let eig = SymmetricEigen::new(self.covariance());
        let mut idx = [0usize, 1, 2];
        idx.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
        let l0 = eig.eigenvalues[idx[0]].max(0.0);
        let l1 = eig.eigenvalues[idx[1]].max(0.0);
        let l2 = eig.eigenvalues[idx[2]].max(0.0);
        if l1.is_nan() || l1 <= 0.0 || !l0.is_finite() {
            return None;
        }
        let n: Vector3<f64> = eig.eigenvectors.column(idx[0]).into_owned().normalize();
        if !n.iter().all(|c| c.is_finite()) {
            return None;
        }
        Some(PlaneFit {
            centroid: self.mean,
            normal: [n[0], n[1], n[2]],
            rms: l0.sqrt(),
            lambda: [l0, l1, l2],
        })
    }
}

/// Running sums of deviations from a fixed shift, for the one-pass moments of
/// [`Moments::of_f32_shifted`] (and of a caller that filters points on the way).
#[derive(Debug, Clone, Copy)]
pub struct ShiftedSums {
    shift: [f64; 3],
    n: u64,
    s: [f64; 3],
    // Σ dᵢdⱼ for (0,0), (0,1), (0,2), (1,1), (1,2), (2,2).
    ss: [f64; 6],
}

impl ShiftedSums {
    /// Empty sums about `shift`.
    pub fn new(shift: [f64; 3]) -> Self {
        Self {
            shift,
            n: 0,
            s: [0.0; 3],
            ss: [0.0; 6],
        }
    }

    /// Adds one point.
    #[inline]
    pub fn add(&mut self, p: &[f32; 3]) {
        let d = [
            f64::from(p[0]) - self.shift[0],
            f64::from(p[1]) - self.shift[1],
            f64::from(p[2]) - self.shift[2],
        ];
        self.n += 1;
        self.s[0] += d[0];
        self.s[1] += d[1];
        self.s[2] += d[2];
        self.ss[0] += d[0] * d[0];
        self.ss[1] += d[0] * d[1];
        self.ss[2] += d[0] * d[2];
        self.ss[3] += d[1] * d[1];
        self.ss[4] += d[1] * d[2];
        self.ss[5] += d[2] * d[2];
    }

    /// The moments of the points added.
    pub fn moments(&self) -> Moments {
        if self.n == 0 {
            return Moments::default();
        }
        let nf = self.n as f64;
        let m = [self.s[0] / nf, self.s[1] / nf, self.s[2] / nf];
        let c = |k: usize, i: usize, j: usize| self.ss[k] - self.s[i] * m[j];
        let (m00, m01, m02, m11, m12, m22) = (
            c(0, 0, 0),
            c(1, 0, 1),
            c(2, 0, 2),
            c(3, 1, 1),
            c(4, 1, 2),
            c(5, 2, 2),
        );
        Moments {
            n: self.n,
            mean: [
                self.shift[0] + m[0],
                self.shift[1] + m[1],
                self.shift[2] + m[2],
            ],
            m2: [[m00, m01, m02], [m01, m11, m12], [m02, m12, m22]],
        }
    }
}

/// A plane fitted by orthogonal least squares.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlaneFit {
    /// Centroid, metres, in the coordinates of the moments.
    pub centroid: [f64; 3],
    /// Unit normal (eigenvector of the smallest eigenvalue); its sign is arbitrary until oriented.
    pub normal: [f64; 3],
    /// RMS of the orthogonal distances, sqrt(λ₀), metres (the paper's Eq. 2.6).
    pub rms: f64,
    /// Eigenvalues of the covariance, ascending, m².
    pub lambda: [f64; 3],
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merge_equals_sequential() {
        let pts: Vec<[f64; 3]> = (0..1000)
            .map(|i| {
                let t = i as f64;
                [t.sin() * 3.0, (t * 0.7).cos() * 2.0, 0.01 * (t * 1.3).sin()]
            })
            .collect();
        let mut all = Moments::default();
        pts.iter().for_each(|&p| all.push(p));
        let mut a = Moments::default();
        let mut b = Moments::default();
        pts[..377].iter().for_each(|&p| a.push(p));
        pts[377..].iter().for_each(|&p| b.push(p));
        a.merge(&b);
        assert_eq!(a.n, all.n);
        for i in 0..3 {
            // Round-off of a sum of 1000 terms of size ~10: well under 1e-10.
            assert!((a.mean[i] - all.mean[i]).abs() < 1e-12);
            for j in 0..3 {
                assert!((a.m2[i][j] - all.m2[i][j]).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn one_pass_shifted_moments_equal_the_two_pass_ones() {
        // A field as the fit holds it: u, v within ±1 m of the centre, w a few mm about 0.4 m.
        let pts: Vec<[f32; 3]> = (0..5000)
            .map(|i| {
                let t = i as f32;
                [
                    (t * 0.37).sin(),
                    (t * 0.11).cos(),
                    0.4 + 0.003 * (t * 1.7).sin() + 0.002 * (t * 0.37).sin(),
                ]
            })
            .collect();
        let two = Moments::of_f32(&pts);
        // Shifted by a point of the set (first moments) and by the mean (a later round).
        for shift in [pts[17].map(f64::from), two.mean] {
            let one = Moments::of_f32_shifted(&pts, shift);
            assert_eq!(one.n, two.n);
            for i in 0..3 {
                // Means: sums of 5000 terms of ≤ 1.4 m, f64 round-off ~5000 × 1e-16 m.
                assert!((one.mean[i] - two.mean[i]).abs() < 1e-12, "mean {i}");
                for j in 0..3 {
                    // Co-moments: Σd² up to 5000 × 2 m² with f64 round-off ~1e-16 relative
                    // per term, so about 1e-12 m² absolute; the smallest (w, w) entry is
                    // ~0.03 m², so this also bounds the relative error of the RMS at ~1e-10.
                    assert!((one.m2[i][j] - two.m2[i][j]).abs() < 1e-10, "m2 {i}{j}");
                }
            }
            let (p1, p2) = (one.plane().unwrap(), two.plane().unwrap());
            assert!((p1.rms - p2.rms).abs() < 1e-12 * p2.rms.max(1e-3));
        }
    }

    #[test]
    fn plane_of_exact_points() {
        // Points exactly on z = 0.5 x: normal ∝ (−0.5, 0, 1), RMS 0.
        let mut m = Moments::default();
        for i in 0..10 {
            for j in 0..10 {
                let x = i as f64 * 0.1;
                m.push([x, j as f64 * 0.1, 0.5 * x]);
            }
        }
        let p = m.plane().unwrap();
        let k = 1.0 / (1.25f64).sqrt();
        let dot = (p.normal[0] * -0.5 * k + p.normal[2] * k).abs();
        assert!((dot - 1.0).abs() < 1e-12);
        assert!(p.rms < 1e-9);
    }
}
