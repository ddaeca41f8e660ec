//! A uniform-grid spatial index over 2-D points: radius queries (strictly inside r, like the
//! reference's radius search) and k-nearest queries. A grid rather than a kd-tree because it is exact,
//! deterministic (ties broken by item index) and has no failure mode on many identical points, which
//! real maps have (lanes sharing a start vertex) and synthetic ones can have in bulk.
//!
//! Distances are f64, and a choice among the nearest ([`Grid::nearest`], the cap of [`Grid::within`])
//! treats distances within [`TIE`] of the last one kept as equal and ranks them by index. Real maps
//! are full of true ties — points resampled evenly along a straight line are equally far from their
//! neighbours on both sides — and rounding orders such a pair one way in one frame and the other way
//! in a rotated one; with a tolerance the choice no longer depends on the frame, so a rigidly moved
//! scene keeps every neighbour.

/// The index. Items are numbered by their position in the slice given to [`Grid::new`].
pub struct Grid {
    cell: f64,
    min: [f64; 2],
    nx: usize,
    ny: usize,
    /// Cell `c` holds `items[start[c]..start[c + 1]]`, in ascending item order.
    start: Vec<u32>,
    items: Vec<u32>,
    points: Vec<[f64; 2]>,
}

/// A grid of at most this many points has one cell. A step's agents (tens) are found faster by one
/// pass over all of them than by visiting cells, and the hits come out in index order, which the
/// callers' sort then only checks.
const SCAN: usize = 64;

/// A neighbour: squared distance and item index.
pub type Hit = (f64, u32);

/// Distances (metres) closer than this to the last neighbour kept count as ties, ranked by index. Far
/// above f64 rounding at map scale (~1e-13 m), far below anything the model could resolve.
pub const TIE: f64 = 1e-6;

/// The k-th smallest distance of `hits` (1 ≤ k ≤ len); reorders them.
fn kth_distance(hits: &mut [Hit], k: usize) -> f64 {
    hits.select_nth_unstable_by(k - 1, |a, b| a.0.total_cmp(&b.0));
    hits[k - 1].0.sqrt()
}

/// Keeps the `k` nearest of `hits` (any order in, any order out): every hit more than [`TIE`] closer
/// than the k-th distance, then the lowest indices among those within [`TIE`] of it.
pub(super) fn keep_nearest(hits: &mut Vec<Hit>, k: usize) {
    if hits.len() <= k {
        return;
    }
    if k == 0 {
        hits.clear();
        return;
    }
    let (sure, tied) = tie_band(kth_distance(hits, k));
    hits.retain(|h| h.0 <= tied);
    // The hits surely among the k (fewer than k of them) first, then the tied ones by index.
    let mut n = 0;
    for i in 0..hits.len() {
        if hits[i].0 < sure {
            hits.swap(i, n);
            n += 1;
        }
    }
    hits[n..].sort_unstable_by_key(|h| h.1);
    hits.truncate(k);
}

/// Squared-distance bounds for a k-th distance `kth`: below the first a hit is surely among the k
/// nearest, up to the second it ties with the k-th.
fn tie_band(kth: f64) -> (f64, f64) {
    let low = kth - TIE;
    let sure = if low > 0.0 { low * low } else { -1.0 };
    (sure, (kth + TIE) * (kth + TIE))
}

impl Grid {
    /// Builds the index with cells of about `cell` metres (one cell for at most [`SCAN`] points). The cell grows when the points spread so far
    /// that the grid would have more than ~4 cells per point (outliers must not blow up memory).
    /// Non-finite points are never returned by a query.
    pub fn new(points: &[[f64; 2]], cell: f64) -> Grid {
        let finite = |p: &[f64; 2]| p[0].is_finite() && p[1].is_finite();
        let mut min = [f64::INFINITY; 2];
        let mut max = [f64::NEG_INFINITY; 2];
        for p in points.iter().filter(|p| finite(p)) {
            for d in 0..2 {
                min[d] = min[d].min(p[d]);
                max[d] = max[d].max(p[d]);
            }
        }
        if min[0] > max[0] {
            min = [0.0; 2];
            max = [0.0; 2];
        }
        let extent = [max[0] - min[0], max[1] - min[1]];
        let budget = (4 * points.len()).max(16) as f64;
        let mut cell = if points.len() <= SCAN {
            // One cell holding every point: a query scans them all, in index order.
            extent[0].max(extent[1]) + 1.0
        } else if cell.is_finite() && cell > 0.0 {
            cell
        } else {
            1.0
        };
        let cells = |c: f64| ((extent[0] / c).floor() + 1.0) * ((extent[1] / c).floor() + 1.0);
        if cells(cell) > budget {
            // Solve (e0/c)(e1/c) ≈ budget, then step up until the floors agree.
            cell = cell
                .max(((extent[0] * extent[1]) / budget).sqrt())
                .max((extent[0].max(extent[1])) / budget);
            while cells(cell) > budget {
                cell *= 1.25;
            }
        }
        let nx = ((extent[0] / cell).floor() as usize) + 1;
        let ny = ((extent[1] / cell).floor() as usize) + 1;
        let mut grid = Grid {
            cell,
            min,
            nx,
            ny,
            start: vec![0; nx * ny + 1],
            items: Vec::with_capacity(points.len()),
            points: points.to_vec(),
        };
        let cell_of: Vec<Option<usize>> = points
            .iter()
            .map(|p| finite(p).then(|| grid.cell_index(*p)))
            .collect();
        for c in cell_of.iter().flatten() {
            grid.start[c + 1] += 1;
        }
        for c in 0..nx * ny {
            grid.start[c + 1] += grid.start[c];
        }
        let mut fill = grid.start.clone();
        grid.items.resize(grid.start[nx * ny] as usize, 0);
        for (i, c) in cell_of.iter().enumerate() {
            if let Some(c) = c {
                grid.items[fill[*c] as usize] = i as u32;
                fill[*c] += 1;
            }
        }
        grid
    }

    /// Item `i`'s point, as the queries measure it.
    pub fn point(&self, i: u32) -> [f64; 2] {
        self.points[i as usize]
    }

    fn coord(&self, v: f64, d: usize) -> isize {
        ((v - self.min[d]) / self.cell).floor() as isize
    }

    fn cell_index(&self, p: [f64; 2]) -> usize {
        let cx = self.coord(p[0], 0).clamp(0, self.nx as isize - 1) as usize;
        let cy = self.coord(p[1], 1).clamp(0, self.ny as isize - 1) as usize;
        cy * self.nx + cx
    }

    fn cell_items(&self, cx: usize, cy: usize) -> &[u32] {
        let c = cy * self.nx + cx;
        &self.items[self.start[c] as usize..self.start[c + 1] as usize]
    }

    /// Every item other than `exclude` strictly within `radius` of `q` (squared distance < radius²),
    /// as (d², index) in no particular order. With more than `max` hits only the `max` nearest are
    /// kept (ties within [`TIE`] by index).
    pub fn within(
        &self,
        q: [f64; 2],
        radius: f64,
        exclude: Option<u32>,
        max: usize,
        out: &mut Vec<Hit>,
    ) {
        out.clear();
        if !(q[0].is_finite() && q[1].is_finite()) || self.items.is_empty() {
            return;
        }
        let r2 = radius * radius;
        let x0 = self.coord(q[0] - radius, 0).max(0);
        let x1 = self.coord(q[0] + radius, 0).min(self.nx as isize - 1);
        let y0 = self.coord(q[1] - radius, 1).max(0);
        let y1 = self.coord(q[1] + radius, 1).min(self.ny as isize - 1);
        for cy in y0..=y1 {
            for cx in x0..=x1 {
                for &i in self.cell_items(cx as usize, cy as usize) {
                    let d2 = super::geometry::dist2(self.points[i as usize], q);
                    if d2 < r2 && Some(i) != exclude {
                        out.push((d2, i));
                    }
                }
            }
        }
        keep_nearest(out, max);
    }

    /// The `k` nearest items to `q` other than `exclude` (ties within [`TIE`] by index), as
    /// (d², index) sorted by index. Rings of cells are visited outwards until no unvisited cell can
    /// hold a closer or tied item.
    pub fn nearest(&self, q: [f64; 2], k: usize, exclude: Option<u32>, out: &mut Vec<Hit>) {
        out.clear();
        if k == 0 || !(q[0].is_finite() && q[1].is_finite()) || self.items.is_empty() {
            return;
        }
        let cx = self.coord(q[0], 0);
        let cy = self.coord(q[1], 1);
        let max_ring =
            self.nx.max(self.ny) as isize + cx.unsigned_abs().max(cy.unsigned_abs()) as isize;
        for ring in 0..=max_ring {
            for y in (cy - ring)..=(cy + ring) {
                if y < 0 || y >= self.ny as isize {
                    continue;
                }
                let on_edge = y == cy - ring || y == cy + ring;
                let step = if on_edge || ring == 0 {
                    1
                } else {
                    2 * ring as usize
                };
                let mut x = cx - ring;
                while x <= cx + ring {
                    if x >= 0 && x < self.nx as isize {
                        for &i in self.cell_items(x as usize, y as usize) {
                            if Some(i) != exclude {
                                out.push((super::geometry::dist2(self.points[i as usize], q), i));
                            }
                        }
                    }
                    x += step as isize;
                }
            }
            if out.len() >= k {
                let kth = kth_distance(out, k);
                // More candidates can only lower the k-th distance, so one beyond the tie band of
                // the current one can never be kept, nor change which are.
                let (_, tied) = tie_band(kth);
                out.retain(|h| h.0 <= tied);
                // An item in a cell beyond ring R is at least R cells away from the query (which
                // lies inside the ring-0 cell). Every item tied with the k-th must have been seen:
                // an unvisited one could still win the tie by a smaller index.
                let reach = ring as f64 * self.cell;
                if kth + TIE < reach {
                    break;
                }
            }
        }
        keep_nearest(out, k);
        out.sort_unstable_by_key(|h| h.1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn brute_within(points: &[[f64; 2]], q: [f64; 2], r: f64) -> Vec<u32> {
        (0..points.len() as u32)
            .filter(|&i| super::super::geometry::dist2(points[i as usize], q) < r * r)
            .collect()
    }

    #[test]
    fn queries_agree_with_brute_force() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut points: Vec<[f64; 2]> = (0..600)
            .map(|_| {
                [
                    rng.random_range(-300.0..300.0),
                    rng.random_range(-200.0..250.0),
                ]
            })
            .collect();
        // Duplicates and an outlier.
        points.extend(std::iter::repeat_n([5.0, 5.0], 80));
        points.push([1.0e5, -3.0e4]);
        let grid = Grid::new(&points, 30.0);
        let mut hits = Vec::new();
        for qi in 0..points.len() {
            let q = points[qi];
            grid.within(q, 50.0, None, usize::MAX, &mut hits);
            hits.sort_unstable_by_key(|h| h.1);
            let got: Vec<u32> = hits.iter().map(|h| h.1).collect();
            assert_eq!(got, brute_within(&points, q, 50.0));

            grid.nearest(q, 16, Some(qi as u32), &mut hits);
            let mut all: Vec<Hit> = (0..points.len() as u32)
                .filter(|&i| i != qi as u32)
                .map(|i| (super::super::geometry::dist2(points[i as usize], q), i))
                .collect();
            all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            let mut want: Vec<u32> = all[..16].iter().map(|h| h.1).collect();
            want.sort();
            let got: Vec<u32> = hits.iter().map(|h| h.1).collect();
            assert_eq!(got, want, "query {qi}");
        }
        // The cap keeps the nearest.
        grid.within([5.0, 5.0], 50.0, Some(81), 10, &mut hits);
        assert_eq!(hits.len(), 10);
        assert!(hits.iter().all(|h| h.0 == 0.0));
    }

    #[test]
    fn empty_and_degenerate_inputs_do_not_panic() {
        let grid = Grid::new(&[], 10.0);
        let mut hits = vec![(1.0, 1)];
        grid.within([0.0, 0.0], 5.0, None, 300, &mut hits);
        assert!(hits.is_empty());
        grid.nearest([0.0, 0.0], 3, None, &mut hits);
        assert!(hits.is_empty());
        let grid = Grid::new(&[[1.0, 1.0]; 5], 10.0);
        grid.nearest([1.0, 1.0], 16, Some(0), &mut hits);
        assert_eq!(
            hits.iter().map(|h| h.1).collect::<Vec<_>>(),
            vec![1, 2, 3, 4]
        );
        let grid = Grid::new(&[[f64::NAN, 0.0], [0.0, 0.0]], 10.0);
        grid.within([0.0, 0.0], 5.0, None, 300, &mut hits);
        assert_eq!(hits, vec![(0.0, 1)]);
    }

    #[test]
    fn ties_do_not_depend_on_the_frame() {
        // Points 0.1 m apart on a line, queried at the middle one with k = 3: 9 and 11 are nearest,
        // then 8 and 12 tie (equal in exact arithmetic) and the lower index must win in every frame.
        let line: Vec<[f64; 2]> = (0..21).map(|i| [0.1 * i as f64 + 0.37, 0.0]).collect();
        let mut exact_flips = 0;
        let mut hits = Vec::new();
        for step in 0..200 {
            let theta = step as f64 * 0.0317;
            let (s, c) = theta.sin_cos();
            let shift = [123.4 + step as f64, -56.7];
            let points: Vec<[f64; 2]> = line
                .iter()
                .map(|p| {
                    [
                        c * p[0] - s * p[1] + shift[0],
                        s * p[0] + c * p[1] + shift[1],
                    ]
                })
                .collect();
            let grid = Grid::new(&points, 0.25);
            grid.nearest(points[10], 3, Some(10), &mut hits);
            let got: Vec<u32> = hits.iter().map(|h| h.1).collect();
            assert_eq!(got, [8, 9, 11], "θ = {theta}");
            let d2 = |i: usize| super::super::geometry::dist2(points[i], points[10]);
            if d2(12) < d2(8) {
                exact_flips += 1;
            }
        }
        // Without the tolerance rounding would pick 12 in these frames.
        assert!(exact_flips > 0);
    }
}
