//! Who is near whom: a uniform grid over aircraft positions, so that each aircraft looks at
//! the aircraft of its own and the eight adjacent cells instead of at every other one.
//!
//! With cells at least as wide as the largest radius asked, every aircraft within that
//! radius of a point lies in the 3 × 3 cells around the point's cell; the grid returns those
//! cells' aircraft, a superset, in ascending index, and the caller applies its exact test
//! (the same test the all-pairs search applies). So the grid changes which pairs are looked
//! at, never what any pair gives: the results are those of the all-pairs search, value for
//! value, at a cost per aircraft that grows with the local density, not with the number of
//! aircraft alive ([`Neighbours::AllPairs`] keeps the all-pairs search as the reference the
//! exactness tests compare with).
//!
//! The grid is a sorted list of (cell key, index): the key orders cells row by row, so the
//! three cells of one row around a point are one contiguous run, found by binary search.
//! Building it is one sort per step; nothing is allocated once the buffers have grown.

use crate::geometry::Vec2;

/// How [`crate::Env`] finds the aircraft near another.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Neighbours {
    /// The grid above [`GRID_FROM`] aircraft, all pairs below (the default): building and
    /// querying a grid costs more than comparing a few dozen pairs.
    #[default]
    Auto,
    /// Always the grid.
    Grid,
    /// Every aircraft against every other: the reference for exactness tests and benchmarks.
    AllPairs,
}

/// Aircraft (alive, or present during a step) above which [`Neighbours::Auto`] uses the grid.
/// On the Frisco routes with 20 to 1,000 aircraft per episode (4 to 20 alive on average) the
/// grid was 10–55 % slower per aircraft-step than all pairs (docs/dense.md).
pub const GRID_FROM: usize = 64;

impl Neighbours {
    /// Whether to search on the grid among `n` aircraft.
    pub fn grid_for(self, n: usize) -> bool {
        match self {
            Neighbours::Auto => n > GRID_FROM,
            Neighbours::Grid => true,
            Neighbours::AllPairs => false,
        }
    }
}

/// Cells per row in the key: more than any layout has (cells are ≥ 1 m wide, so ±2^30 m).
const ROW: i64 = 1 << 31;

/// A uniform grid over a set of points (see the module doc).
#[derive(Debug, Clone, Default)]
pub struct Grid {
    cell: f64,
    /// (cell key, point index), sorted.
    entries: Vec<(i64, usize)>,
}

impl Grid {
    /// Indexes the points `(index, position)`, cells `cell` metres wide (at least 1 m).
    pub fn build(&mut self, cell: f64, points: impl Iterator<Item = (usize, Vec2)>) {
        self.cell = if cell.is_finite() { cell.max(1.0) } else { 1.0 };
        self.entries.clear();
        for (i, p) in points {
            let (cx, cy) = self.cell_of(p);
            self.entries.push((key(cx, cy), i));
        }
        self.entries.sort_unstable();
    }

    fn cell_of(&self, p: Vec2) -> (i64, i64) {
        // Clamped so a far-off (or non-finite) point cannot overflow the key; such a point
        // lands in an edge cell and is still returned to every query near that edge.
        let c =
            |x: f64| ((x / self.cell).floor()).clamp(-(ROW as f64) / 2.0, ROW as f64 / 2.0) as i64;
        (c(p.x), c(p.y))
    }

    /// Appends to `out`, in ascending index, the points in the 3 × 3 cells around `p`:
    /// every point within one cell width of `p`, and some farther ones.
    pub fn near(&self, p: Vec2, out: &mut Vec<usize>) {
        let start = out.len();
        let (cx, cy) = self.cell_of(p);
        for x in cx - 1..=cx + 1 {
            let lo = self.entries.partition_point(|e| e.0 < key(x, cy - 1));
            let hi = self.entries.partition_point(|e| e.0 <= key(x, cy + 1));
            out.extend(self.entries[lo..hi].iter().map(|e| e.1));
        }
        out[start..].sort_unstable();
    }
}

fn key(cx: i64, cy: i64) -> i64 {
    cx * ROW + cy
}

#[cfg(test)]
mod tests {
    use super::Grid;
    use crate::geometry::Vec2;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn the_grid_returns_every_point_within_one_cell_in_ascending_index(
            pts in proptest::collection::vec((-5e4f64..5e4, -5e4f64..5e4), 1..200),
            cell in 10.0f64..5000.0,
            q in (-5e4f64..5e4, -5e4f64..5e4),
        ) {
            let mut g = Grid::default();
            g.build(cell, pts.iter().enumerate().map(|(i, &(x, y))| (i, Vec2::new(x, y))));
            let mut got = Vec::new();
            let p = Vec2::new(q.0, q.1);
            g.near(p, &mut got);
            prop_assert!(got.windows(2).all(|w| w[0] < w[1]));
            for (i, &(x, y)) in pts.iter().enumerate() {
                if (Vec2::new(x, y) - p).norm() <= cell {
                    prop_assert!(got.contains(&i), "point {i} at {x},{y} missed");
                }
            }
        }
    }
}
