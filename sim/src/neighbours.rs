//! Who is near whom: a uniform grid over aircraft positions, so that each aircraft looks at
//! the aircraft of its own and the eight adjacent cells instead of at every other one.
//!
//! With cells at least as wide as the largest radius asked, every aircraft within that
//! radius of a point lies in the 3 × 3 cells around the point's cell; the grid scans those
//! cells' positions (kept beside the indices, in cell order, so the scan reads memory in
//! order) and returns the aircraft within the radius and a hair more, a superset of what
//! the caller accepts, in no particular order. The caller applies its exact test (the same
//! test the all-pairs search applies) and breaks every tie by aircraft index, never by the
//! order it was handed the candidates in. So the grid changes which pairs are
//! looked at, never what any pair gives: the results are those of the all-pairs search, value for
//! value, at a cost per aircraft that grows with the local density, not with the number of
//! aircraft alive ([`Neighbours::AllPairs`] keeps the all-pairs search as the reference the
//! exactness tests compare with).
//!
//! The grid is a table over the points' bounding box, built by a counting sort: each cell's
//! points are one run of an index list, and the table orders cells column by column, so the
//! three cells of one column around a point are one contiguous run, found in O(1). Building
//! it is linear in the points and cells (at most a few cells per point: farther-spread
//! points get wider cells); nothing is allocated once the buffers have grown.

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

/// Most cells a grid's table may have per point indexed (plus a floor): beyond it the cells
/// are widened (a far-off point would otherwise make the table huge); wider cells still
/// hold everything within one original width, so queries stay exact, only less selective.
const CELLS_PER_POINT: usize = 16;
const CELLS_FLOOR: usize = 4096;

/// Cell coordinates are clamped to ±2^30 so no arithmetic on them can overflow.
const CELL_LIMIT: f64 = (1u64 << 30) as f64;

/// A uniform grid over a set of points (see the module doc).
#[derive(Debug, Clone, Default)]
pub struct Grid {
    cell: f64,
    /// The table's first cell and its size in cells: cell (x, y) is entry
    /// (x - x0) · ny + (y - y0), so the three cells (x, y - 1 ..= y + 1) are adjacent.
    x0: i64,
    y0: i64,
    nx: i64,
    ny: i64,
    /// Where each cell's points start in `ids`, and one past the last cell's end.
    start: Vec<u32>,
    /// The points' indices, cell by cell.
    ids: Vec<usize>,
    /// The points' positions, in the order of `ids`.
    pos: Vec<Vec2>,
    /// Points too far apart for any table (only non-finite positions do that): one cell,
    /// every query gets every point.
    one_cell: bool,
    /// The points being indexed, with their cells (scratch).
    points: Vec<(usize, Vec2, i64, i64)>,
}

impl Grid {
    /// Indexes the points `(index, position)`, cells `cell` metres wide (at least 1 m, wider
    /// where the points are spread too far for the table): a counting sort, no comparisons.
    pub fn build(&mut self, cell: f64, points: impl Iterator<Item = (usize, Vec2)>) {
        self.cell = if cell.is_finite() { cell.max(1.0) } else { 1.0 };
        self.points.clear();
        self.points.extend(points.map(|(i, p)| (i, p, 0, 0)));
        let cap = (self.points.len() * CELLS_PER_POINT + CELLS_FLOOR) as i64;
        self.one_cell = false;
        for widened in 0.. {
            let (mut lo, mut hi) = ((i64::MAX, i64::MAX), (i64::MIN, i64::MIN));
            for k in 0..self.points.len() {
                let (cx, cy) = self.cell_of(self.points[k].1);
                self.points[k].2 = cx;
                self.points[k].3 = cy;
                lo = (lo.0.min(cx), lo.1.min(cy));
                hi = (hi.0.max(cx), hi.1.max(cy));
            }
            if self.points.is_empty() {
                (self.x0, self.y0, self.nx, self.ny) = (0, 0, 0, 0);
                break;
            }
            (self.x0, self.y0) = lo;
            (self.nx, self.ny) = (hi.0 - lo.0 + 1, hi.1 - lo.1 + 1);
            if self.nx.saturating_mul(self.ny) <= cap {
                break;
            }
            if widened == 64 {
                self.one_cell = true;
                for k in 0..self.points.len() {
                    (self.points[k].2, self.points[k].3) = (0, 0);
                }
                (self.x0, self.y0, self.nx, self.ny) = (0, 0, 1, 1);
                break;
            }
            self.cell *= 2.0;
        }
        let cells = (self.nx * self.ny) as usize;
        self.start.clear();
        self.start.resize(cells + 1, 0);
        for &(_, _, cx, cy) in &self.points {
            self.start[((cx - self.x0) * self.ny + (cy - self.y0)) as usize + 1] += 1;
        }
        for c in 1..=cells {
            self.start[c] += self.start[c - 1];
        }
        self.ids.clear();
        self.ids.resize(self.points.len(), 0);
        self.pos.clear();
        self.pos.resize(self.points.len(), Vec2::new(0.0, 0.0));
        // Fill each cell from its start; `start[c]` ends at cell c + 1's start, then the
        // shift below restores it.
        for &(i, p, cx, cy) in &self.points {
            let c = ((cx - self.x0) * self.ny + (cy - self.y0)) as usize;
            self.ids[self.start[c] as usize] = i;
            self.pos[self.start[c] as usize] = p;
            self.start[c] += 1;
        }
        for c in (1..=cells).rev() {
            self.start[c] = self.start[c - 1];
        }
        self.start[0] = 0;
    }

    /// The cells' width, metres (as built: perhaps wider than asked).
    pub fn cell_m(&self) -> f64 {
        self.cell
    }

    fn cell_of(&self, p: Vec2) -> (i64, i64) {
        // Clamped so a far-off (or non-finite) point cannot overflow; such a point lands in
        // an edge cell and is still returned to every query near that edge.
        (
            floor_clamped(p.x / self.cell),
            floor_clamped(p.y / self.cell),
        )
    }

    /// Appends to `out` each point within `radius` of `p` once, in no particular order, and
    /// perhaps a few just beyond: the cut keeps a relative margin of [`CUT_MARGIN`] over the
    /// radius, so no rounding in the caller's own test can lose a point it would accept, and
    /// keeps points whose distance is not a number (the caller's `d² > r²` keeps them too).
    /// Only the cells within `radius` of `p`'s cell are looked at (3 × 3 cells for a radius
    /// up to one cell, 5 × 5 up to two, ...).
    pub fn near(&self, p: Vec2, radius: f64, out: &mut Vec<usize>) {
        self.near_each(p, radius, |i, _| out.push(i));
    }

    /// The smallest squared distance from `p` to a point of [`Grid::near`] other than
    /// point `skip` (infinity when there is none; a distance that is not a number is
    /// passed over, as `f64::min` passes it over).
    pub fn nearest_d2(&self, p: Vec2, radius: f64, skip: usize) -> f64 {
        let mut best = f64::INFINITY;
        self.near_each(p, radius, |i, d2| {
            if i != skip {
                best = best.min(d2);
            }
        });
        best
    }

    /// Calls `f(index, d²)` for each point of [`Grid::near`], `d²` its squared distance
    /// from `p` as `(p - position).norm2()` gives it: a caller that wants the distance gets
    /// it here instead of fetching the point's position from wherever it keeps it.
    pub fn near_each(&self, p: Vec2, radius: f64, mut f: impl FnMut(usize, f64)) {
        if self.one_cell {
            for (&i, &q) in self.ids.iter().zip(&self.pos) {
                f(i, (p - q).norm2());
            }
            return;
        }
        let (cx, cy) = self.cell_of(p);
        // Rings of cells around p's: a radius of NaN or beyond the table takes the table.
        let rings = ceil_clamped(radius / self.cell);
        let (ylo, yhi) = (
            (cy - rings).max(self.y0),
            (cy + rings).min(self.y0 + self.ny - 1),
        );
        if ylo > yhi {
            return;
        }
        // A NaN radius keeps every candidate (NaN > x is false).
        let cut2 = radius * radius * (1.0 + CUT_MARGIN);
        for x in (cx - rings).max(self.x0)..=(cx + rings).min(self.x0 + self.nx - 1) {
            let row = (x - self.x0) * self.ny - self.y0;
            let (a, b) = (
                self.start[(row + ylo) as usize] as usize,
                self.start[(row + yhi) as usize + 1] as usize,
            );
            for (&i, &q) in self.ids[a..b].iter().zip(&self.pos[a..b]) {
                let d2 = (p - q).norm2();
                if d2 <= cut2 || d2.is_nan() {
                    f(i, d2);
                }
            }
        }
    }
}

impl Grid {
    /// Appends to `out` each pair of points within `radius` of each other once, as (lower
    /// index, higher), in no particular order, with the margin of [`Grid::near`]. Cells at
    /// least `radius` wide (as built for it) put every such pair in one cell or two adjacent
    /// ones, so each cell is paired with itself and four neighbours (the cell above it and
    /// the three of the next column): every pair looked at once, not once from each end.
    pub fn pairs(&self, radius: f64, out: &mut Vec<(usize, usize)>) {
        let cut2 = radius * radius * (1.0 + CUT_MARGIN);
        let keep = |i: usize, p: Vec2, j: usize, q: Vec2, out: &mut Vec<(usize, usize)>| {
            let d2 = (p - q).norm2();
            if d2 <= cut2 || d2.is_nan() {
                out.push((i.min(j), i.max(j)));
            }
        };
        if self.one_cell || self.cell < radius || radius.is_nan() {
            // Cells narrower than the radius (or none): each point's neighbours, one end kept.
            let mut near = Vec::new();
            for (&i, &p) in self.ids.iter().zip(&self.pos) {
                near.clear();
                self.near(p, radius, &mut near);
                out.extend(near.iter().filter(|&&j| j > i).map(|&j| (i, j)));
            }
            return;
        }
        let run = |x: i64, ylo: i64, yhi: i64| -> std::ops::Range<usize> {
            let (ylo, yhi) = (ylo.max(self.y0), yhi.min(self.y0 + self.ny - 1));
            if x >= self.x0 + self.nx || ylo > yhi {
                return 0..0;
            }
            let row = (x - self.x0) * self.ny - self.y0;
            self.start[(row + ylo) as usize] as usize..self.start[(row + yhi) as usize + 1] as usize
        };
        for x in self.x0..self.x0 + self.nx {
            for y in self.y0..self.y0 + self.ny {
                let here = run(x, y, y);
                if here.is_empty() {
                    continue;
                }
                let (up, next) = (run(x, y + 1, y + 1), run(x + 1, y - 1, y + 1));
                for a in here.clone() {
                    let (i, p) = (self.ids[a], self.pos[a]);
                    for b in (a + 1..here.end).chain(up.clone()).chain(next.clone()) {
                        keep(i, p, self.ids[b], self.pos[b], out);
                    }
                }
            }
        }
    }
}

/// ⌊v⌋ within ±[`CELL_LIMIT`] (0 for NaN), as `v.floor().clamp(..) as i64` gives it, without
/// the call into libm that `floor` is on the x86-64 baseline (two per query, and they showed).
fn floor_clamped(v: f64) -> i64 {
    let v = v.clamp(-CELL_LIMIT, CELL_LIMIT);
    let t = v as i64;
    if (t as f64) > v { t - 1 } else { t }
}

/// ⌈v⌉ within [1, [`CELL_LIMIT`]] (0 for NaN), as `v.ceil().clamp(..) as i64` gives it.
fn ceil_clamped(v: f64) -> i64 {
    let v = v.clamp(1.0, CELL_LIMIT);
    let t = v as i64;
    if (t as f64) < v { t + 1 } else { t }
}

/// Relative margin of [`Grid::near`]'s distance cut over the radius squared: far above the
/// rounding of one squared distance (a few ulps), far below any distance that matters.
pub const CUT_MARGIN: f64 = 1e-9;

#[cfg(test)]
mod tests {
    use super::Grid;
    use crate::geometry::Vec2;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn the_grid_returns_every_point_within_the_radius_once(
            pts in proptest::collection::vec((-5e4f64..5e4, -5e4f64..5e4), 1..200),
            cell in 10.0f64..5000.0,
            rings in 0.2f64..3.0,
            q in (-5e4f64..5e4, -5e4f64..5e4),
        ) {
            let radius = cell * rings;
            let mut g = Grid::default();
            g.build(cell, pts.iter().enumerate().map(|(i, &(x, y))| (i, Vec2::new(x, y))));
            let mut got = Vec::new();
            let p = Vec2::new(q.0, q.1);
            g.near(p, radius, &mut got);
            let mut once = got.clone();
            once.sort_unstable();
            once.dedup();
            prop_assert_eq!(once.len(), got.len(), "a point returned twice");
            for (i, &(x, y)) in pts.iter().enumerate() {
                let d = (Vec2::new(x, y) - p).norm();
                if d <= radius {
                    prop_assert!(got.contains(&i), "point {i} at {x},{y} missed");
                } else if d > radius * (1.0 + super::CUT_MARGIN) {
                    prop_assert!(!got.contains(&i), "point {i} at {d} m, beyond {radius} m, returned");
                }
            }
        }
    }

    proptest! {
        #[test]
        fn the_nearest_distance_on_the_grid_is_the_least_one_within_the_radius(
            pts in proptest::collection::vec((-5e3f64..5e3, -5e3f64..5e3), 1..200),
            cell in 10.0f64..2000.0,
            rings in 0.2f64..3.0,
            q in (-6e3f64..6e3, -6e3f64..6e3),
            skip in 0usize..200,
        ) {
            let radius = cell * rings;
            let mut g = Grid::default();
            g.build(cell, pts.iter().enumerate().map(|(i, &(x, y))| (i, Vec2::new(x, y))));
            let p = Vec2::new(q.0, q.1);
            let cut2 = radius * radius * (1.0 + super::CUT_MARGIN);
            let want = pts
                .iter()
                .enumerate()
                .filter(|&(i, _)| i != skip)
                .map(|(_, &(x, y))| (p - Vec2::new(x, y)).norm2())
                .filter(|&d2| d2 <= cut2)
                .fold(f64::INFINITY, f64::min);
            prop_assert_eq!(g.nearest_d2(p, radius, skip), want);
        }
    }

    proptest! {
        #[test]
        fn the_grid_pairs_every_two_points_within_the_radius_once(
            pts in proptest::collection::vec((-3e3f64..3e3, -3e3f64..3e3), 1..150),
            cell in 10.0f64..2000.0,
            wider in 1.0f64..3.0,
            narrower in prop::bool::ANY,
        ) {
            // Cells at least the radius wide (the fast path), or narrower (the fallback).
            let radius = if narrower { cell * wider } else { cell / wider };
            let mut g = Grid::default();
            g.build(cell, pts.iter().enumerate().map(|(i, &(x, y))| (i, Vec2::new(x, y))));
            let mut got = Vec::new();
            g.pairs(radius, &mut got);
            let mut once = got.clone();
            once.sort_unstable();
            once.dedup();
            prop_assert_eq!(once.len(), got.len(), "a pair returned twice");
            for &(i, j) in &got {
                prop_assert!(i < j);
            }
            for i in 0..pts.len() {
                for j in i + 1..pts.len() {
                    let d = (Vec2::new(pts[i].0, pts[i].1) - Vec2::new(pts[j].0, pts[j].1)).norm();
                    if d <= radius {
                        prop_assert!(once.binary_search(&(i, j)).is_ok(), "pair {i},{j} at {d} missed");
                    } else if d > radius * (1.0 + super::CUT_MARGIN) {
                        prop_assert!(once.binary_search(&(i, j)).is_err(), "pair {i},{j} at {d} returned");
                    }
                }
            }
        }
    }

    proptest! {
        #[test]
        fn the_inline_floor_and_ceil_are_libms(v in proptest::num::f64::ANY) {
            let floor = v.floor().clamp(-super::CELL_LIMIT, super::CELL_LIMIT) as i64;
            let ceil = v.ceil().clamp(1.0, super::CELL_LIMIT) as i64;
            prop_assert_eq!(super::floor_clamped(v), floor);
            prop_assert_eq!(super::ceil_clamped(v), ceil);
        }
    }

    #[test]
    fn far_off_and_non_finite_points_widen_the_cells_and_miss_nothing() {
        let pts = [
            Vec2::new(0.0, 0.0),
            Vec2::new(30.0, 40.0),
            Vec2::new(1e12, -1e12),
            Vec2::new(f64::INFINITY, 0.0),
            Vec2::new(f64::NAN, 5.0),
        ];
        let mut g = Grid::default();
        g.build(100.0, pts.iter().copied().enumerate());
        let mut got = Vec::new();
        g.near(Vec2::new(10.0, 10.0), 100.0, &mut got);
        assert!(got.contains(&0) && got.contains(&1), "{got:?}");
        let mut once = got.clone();
        once.sort_unstable();
        once.dedup();
        assert_eq!(once.len(), got.len());
    }
}
