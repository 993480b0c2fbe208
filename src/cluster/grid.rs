//! Step 1: division of the frame into fields.
//!
//! In: the frozen [`Frame`] and a [`Layout`] (field size, named rectangles, exclusions, crop).
//! Out: a [`Grid`]: the list of fields ([`FieldDef`]) and the assignment of a frame point to the
//! fields that hold it. A point lies in at most one grid field and in any number of named
//! rectangles.

use super::ClusterError;
use super::frame::Frame;

/// An axis-aligned rectangle in frame coordinates (u, v), metres from the frame origin.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Rect {
    /// Minimum u, metres.
    pub u0: f64,
    /// Minimum v, metres.
    pub v0: f64,
    /// Maximum u, metres.
    pub u1: f64,
    /// Maximum v, metres.
    pub v1: f64,
}

impl Rect {
    /// True when (u, v) lies inside, edges included.
    #[inline]
    pub fn contains(&self, u: f64, v: f64) -> bool {
        u >= self.u0 && u <= self.u1 && v >= self.v0 && v <= self.v1
    }

    /// Width × height, m².
    pub fn area(&self) -> f64 {
        (self.u1 - self.u0) * (self.v1 - self.v0)
    }

    /// Diagonal, metres (the paper's D).
    pub fn diagonal(&self) -> f64 {
        (self.u1 - self.u0).hypot(self.v1 - self.v0)
    }
}

/// A configured rectangle with its own name, analysed like a grid field.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NamedRect {
    /// Field id, e.g. `fragment` (letters, digits, `_` and `-`).
    pub name: String,
    /// Its extent in the frame.
    pub rect: Rect,
}

/// How the surface is divided into fields.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Layout {
    /// Field size (du, dv), metres.
    pub field_size: [f64; 2],
    /// Whether the regular grid is analysed (false: only the named rectangles).
    pub grid: bool,
    /// Named rectangles analysed alongside (or, with `grid = false`, instead of) the grid.
    pub named: Vec<NamedRect>,
    /// Rectangles whose points are removed before any step (windows, cornices, a stair).
    pub exclusions: Vec<Rect>,
    /// Points farther than this from the reference plane (|w|, metres) are dropped.
    pub max_offset: Option<f64>,
}

impl Layout {
    /// A plain square grid.
    pub fn square(size_m: f64) -> Self {
        Self {
            field_size: [size_m, size_m],
            grid: true,
            named: Vec::new(),
            exclusions: Vec::new(),
            max_offset: None,
        }
    }
}

/// One field: a grid cell or a named rectangle.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FieldDef {
    /// `RRR_CCC` for grid cells (row along v from the bottom, column along u from the left,
    /// zero-based), or the configured name.
    pub id: String,
    /// Grid row, if a grid cell.
    pub row: Option<u32>,
    /// Grid column, if a grid cell.
    pub col: Option<u32>,
    /// Extent in the frame, metres.
    pub rect: Rect,
}

impl FieldDef {
    /// Centre (u, v) of the rectangle: the local origin of the field's points and the point where
    /// the plane's offset is evaluated.
    pub fn centre(&self) -> [f64; 2] {
        [
            (self.rect.u0 + self.rect.u1) / 2.0,
            (self.rect.v0 + self.rect.v1) / 2.0,
        ]
    }
}

/// The fields of a structure and the point-to-field assignment.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Grid {
    /// Every field: grid cells first (row-major from the bottom-left), then named rectangles.
    pub fields: Vec<FieldDef>,
    /// Column boundaries along u, metres (ncols + 1 values).
    pub u_edges: Vec<f64>,
    /// Row boundaries along v, metres (nrows + 1 values).
    pub v_edges: Vec<f64>,
    /// Nominal field size, metres.
    pub field_size: [f64; 2],
    /// The layout it was made from.
    pub layout: Layout,
    /// Number of grid cells (the first `n_cells` entries of `fields`).
    pub n_cells: usize,
}

/// Boundaries of cells of width `d` over `[0, size]`: a leftover strip narrower than half a cell
/// joins its neighbour, a wider one is a cell of its own.
fn edges(size: f64, d: f64) -> Vec<f64> {
    let n = (size / d).floor() as usize;
    if n == 0 {
        return vec![0.0, size];
    }
    let rest = size - n as f64 * d;
    let mut e: Vec<f64> = (0..=n).map(|i| i as f64 * d).collect();
    if rest >= d / 2.0 {
        e.push(size);
    } else if let Some(last) = e.last_mut() {
        *last = size;
    }
    e
}

/// Cells beyond this are refused: a 10 m × 10 m grid over 10 km × 10 km is 10⁶ cells.
const MAX_CELLS: usize = 4_000_000;

impl Grid {
    /// Lays the grid over the frame's extent.
    pub fn new(frame: &Frame, layout: &Layout) -> Result<Self, ClusterError> {
        let [du, dv] = layout.field_size;
        if !(du > 0.0 && dv > 0.0 && du.is_finite() && dv.is_finite()) {
            return Err(ClusterError::Params(format!(
                "field size must be positive metres, got {du} × {dv}"
            )));
        }
        let cols = ((frame.size[0] / du).ceil() as usize).max(1);
        let rows = ((frame.size[1] / dv).ceil() as usize).max(1);
        if layout.grid && cols.saturating_mul(rows) > MAX_CELLS {
            return Err(ClusterError::Params(format!(
                "a {du} m × {dv} m grid over {:.1} m × {:.1} m would have {} fields (limit {MAX_CELLS})",
                frame.size[0],
                frame.size[1],
                cols.saturating_mul(rows)
            )));
        }
        let (u_edges, v_edges) = if layout.grid {
            (edges(frame.size[0], du), edges(frame.size[1], dv))
        } else {
            (vec![], vec![])
        };
        let mut fields = Vec::new();
        if layout.grid {
            for r in 0..v_edges.len() - 1 {
                for c in 0..u_edges.len() - 1 {
                    fields.push(FieldDef {
                        id: format!("{r:03}_{c:03}"),
                        row: Some(r as u32),
                        col: Some(c as u32),
                        rect: Rect {
                            u0: u_edges[c],
                            v0: v_edges[r],
                            u1: u_edges[c + 1],
                            v1: v_edges[r + 1],
                        },
                    });
                }
            }
        }
        let n_cells = fields.len();
        for n in &layout.named {
            let r = n.rect;
            if !(r.u1 > r.u0 && r.v1 > r.v0) {
                return Err(ClusterError::Params(format!(
                    "named field {:?} has an empty rectangle",
                    n.name
                )));
            }
            if fields.iter().any(|f| f.id == n.name) {
                return Err(ClusterError::Params(format!(
                    "field id {:?} is used twice",
                    n.name
                )));
            }
            fields.push(FieldDef {
                id: n.name.clone(),
                row: None,
                col: None,
                rect: r,
            });
        }
        if fields.is_empty() {
            return Err(ClusterError::Params("the layout defines no field".into()));
        }
        Ok(Self {
            fields,
            u_edges,
            v_edges,
            field_size: layout.field_size,
            layout: layout.clone(),
            n_cells,
        })
    }

    /// Number of grid columns.
    pub fn cols(&self) -> usize {
        self.u_edges.len().saturating_sub(1)
    }

    /// Number of grid rows.
    pub fn rows(&self) -> usize {
        self.v_edges.len().saturating_sub(1)
    }

    /// True when a frame point is removed by the crop or an exclusion. Called for every point
    /// placed: the crop test is inlined, the rectangle loop (most layouts have none) is not, so
    /// that callers stay small enough to inline.
    #[inline(always)]
    pub fn excluded(&self, q: [f64; 3]) -> bool {
        #[inline(never)]
        fn in_rectangles(grid: &Grid, q: [f64; 3]) -> bool {
            grid.layout
                .exclusions
                .iter()
                .any(|r| r.contains(q[0], q[1]))
        }
        self.layout.max_offset.is_some_and(|m| q[2].abs() > m)
            || (!self.layout.exclusions.is_empty() && in_rectangles(self, q))
    }

    /// The grid cell holding (u, v), if any. Points within a round-off tolerance outside the
    /// extent are kept in the edge cell so that the reference's own extreme points count.
    #[inline]
    pub fn cell(&self, u: f64, v: f64) -> Option<usize> {
        let cols = self.cols();
        let rows = self.rows();
        if cols == 0 || rows == 0 {
            return None;
        }
        let umax = self.u_edges[cols];
        let vmax = self.v_edges[rows];
        let tol_u = 1e-9 * (1.0 + umax);
        let tol_v = 1e-9 * (1.0 + vmax);
        if !(u >= -tol_u && u <= umax + tol_u && v >= -tol_v && v <= vmax + tol_v) {
            return None;
        }
        let c = ((u / self.field_size[0]).floor().max(0.0) as usize).min(cols - 1);
        let r = ((v / self.field_size[1]).floor().max(0.0) as usize).min(rows - 1);
        Some(r * cols + c)
    }

    /// Calls `f` with the index of every field holding the frame point `q` (after the crop and
    /// the exclusions).
    #[inline]
    pub fn assign(&self, q: [f64; 3], mut f: impl FnMut(usize)) {
        if self.excluded(q) {
            return;
        }
        if let Some(i) = self.cell(q[0], q[1]) {
            f(i);
        }
        for (k, n) in self.layout.named.iter().enumerate() {
            if n.rect.contains(q[0], q[1]) {
                f(self.n_cells + k);
            }
        }
    }

    /// Index of a field by id.
    pub fn index_of(&self, id: &str) -> Option<usize> {
        self.fields.iter().position(|f| f.id == id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn leftover_strips_merge_or_stand_alone() {
        // 7.5 m in 2 m cells: 3 cells and a 1.5 m strip (≥ 1 m): a fourth, narrow cell.
        assert_eq!(edges(7.5, 2.0), vec![0.0, 2.0, 4.0, 6.0, 7.5]);
        // 6.9 m: 3 cells and a 0.9 m strip (< 1 m): it widens the last cell to 2.9 m.
        assert_eq!(edges(6.9, 2.0), vec![0.0, 2.0, 4.0, 6.9]);
        // Smaller than one cell: one cell.
        assert_eq!(edges(1.2, 2.0), vec![0.0, 1.2]);
        // Exactly 3 cells.
        assert_eq!(edges(6.0, 2.0), vec![0.0, 2.0, 4.0, 6.0]);
    }
}
