//! Polyline geometry of the AV2 map conversion: arc-length resampling and the derived lane centerline
//! (ports of av2's `interp_arc` and `compute_midpoint_line`), and the cutting of drivable-area rings into
//! road-edge pieces together with its exact inverse.

use crate::scene::Point;

/// Points of a centerline derived from the two boundaries: av2's `NUM_CENTERLINE_INTERP_PTS`, the count
/// its map API (`ArgoverseStaticMap::get_lane_segment_centerline`) passes to `compute_midpoint_line`.
pub const DERIVED_CENTERLINE_POINTS: usize = 10;

/// Longest road-edge piece, metres (2-D length, as the model measures segments).
pub const ROAD_EDGE_MAX_LENGTH: f64 = 20.0;

/// Relative slack on [`ROAD_EDGE_MAX_LENGTH`]: the parts of a subdivided segment are exactly
/// `length / k ≤ max` in real numbers but may come out a few ulps longer once rounded; without the
/// slack a second cut would subdivide them again and cutting would not be idempotent.
const LENGTH_SLACK: f64 = 1e-9;

fn dist2(a: &Point, b: &Point) -> f64 {
    (b.x - a.x).hypot(b.y - a.y)
}

fn dist3(a: &Point, b: &Point) -> f64 {
    let (dx, dy, dz) = (b.x - a.x, b.y - a.y, b.z - a.z);
    (dx * dx + dy * dy + dz * dz).sqrt()
}

fn lerp(a: &Point, b: &Point, t: f64) -> Point {
    Point {
        x: a.x + (b.x - a.x) * t,
        y: a.y + (b.y - a.y) * t,
        z: a.z + (b.z - a.z) * t,
    }
}

fn midpoint(a: &Point, b: &Point) -> Point {
    Point {
        x: (a.x + b.x) / 2.0,
        y: (a.y + b.y) / 2.0,
        z: (a.z + b.z) / 2.0,
    }
}

/// `n` points equally spaced by 3-D arc length along `points`, first and last included: av2's
/// `interp_arc` (same normalised cumulative arc, same bin search), except that a zero-length segment
/// yields its start point where av2 would divide by zero.
pub fn resample(points: &[Point], n: usize) -> Vec<Point> {
    let Some(first) = points.first() else {
        return Vec::new();
    };
    let chords: Vec<f64> = points.windows(2).map(|w| dist3(&w[0], &w[1])).collect();
    let total: f64 = chords.iter().sum();
    if points.len() == 1 || total <= 0.0 || !total.is_finite() {
        return vec![*first; n];
    }
    let chords: Vec<f64> = chords.iter().map(|c| c / total).collect();
    let mut cumulative = Vec::with_capacity(points.len());
    cumulative.push(0.0);
    let mut sum = 0.0;
    for c in &chords {
        sum += c;
        cumulative.push(sum);
    }
    let last_segment = points.len() - 1;
    let step = if n > 1 { 1.0 / (n - 1) as f64 } else { 0.0 };
    (0..n)
        .map(|k| {
            // numpy's linspace: k·step, with the end point set exactly.
            let s = if n > 1 && k == n - 1 {
                1.0
            } else {
                k as f64 * step
            };
            // numpy's digitize: the number of cumulative values ≤ s, clamped to a real segment.
            let bin = cumulative.partition_point(|&c| c <= s);
            let bin = if s <= 0.0 {
                1
            } else if s >= 1.0 {
                last_segment
            } else {
                bin.clamp(1, last_segment)
            };
            let chord = chords[bin - 1];
            let t = if chord > 0.0 {
                (s - cumulative[bin - 1]) / chord
            } else {
                0.0
            };
            lerp(&points[bin - 1], &points[bin], t)
        })
        .collect()
}

/// The centerline of a lane from its two boundaries, as av2's `compute_midpoint_line` with its map
/// API's point count: both boundaries resampled to [`DERIVED_CENTERLINE_POINTS`] points, then averaged.
/// A boundary of a single point (a cul-de-sac) is pivoted around instead: the centerline then has one
/// point per vertex of the other boundary. av2 drops z in that case; we average it like the other case.
pub fn derive_centerline(left: &[Point], right: &[Point]) -> Vec<Point> {
    match (left, right) {
        ([], other) | (other, []) => other.to_vec(),
        ([pivot], arc) | (arc, [pivot]) => arc.iter().map(|p| midpoint(pivot, p)).collect(),
        _ => {
            let left = resample(left, DERIVED_CENTERLINE_POINTS);
            let right = resample(right, DERIVED_CENTERLINE_POINTS);
            left.iter()
                .zip(&right)
                .map(|(l, r)| midpoint(l, r))
                .collect()
        }
    }
}

fn is_too_long(length: f64) -> bool {
    length > ROAD_EDGE_MAX_LENGTH * (1.0 + LENGTH_SLACK)
}

/// How many equal parts a segment of this length is cut into (1 when it is short enough).
fn parts_of(length: f64) -> usize {
    if is_too_long(length) {
        // A finite length ≥ 20 m divided by 20 m: the ceil is ≥ 2 and fits a usize for any real map.
        (length / ROAD_EDGE_MAX_LENGTH).ceil() as usize
    } else {
        1
    }
}

/// The `m`-th of the `k − 1` points that cut segment a→b into `k` equal parts. [`uncut_ring`]
/// recognises exactly these values, so both sides must compute them the same way.
fn cut_point(a: &Point, b: &Point, k: usize, m: usize) -> Point {
    lerp(a, b, m as f64 / k as f64)
}

/// How many points [`cut_ring`] makes of `ring` (in f64, so that a ring too long for memory counts
/// without overflowing): readers refuse rings that would give more than a scene may hold.
pub fn cut_ring_points(ring: &[Point]) -> f64 {
    let Some(first) = ring.first() else {
        return 0.0;
    };
    let closing = [*ring.last().unwrap_or(first), *first];
    let parts: f64 = ring
        .windows(2)
        .chain(std::iter::once(&closing[..]))
        .map(|w| {
            let length = dist2(&w[0], &w[1]);
            match is_too_long(length) {
                true => (length / ROAD_EDGE_MAX_LENGTH).ceil(),
                false => 1.0,
            }
        })
        .sum();
    // Each piece repeats the point where the previous one ended; at most one piece per part.
    2.0 * parts + 1.0
}

/// Cuts a drivable-area ring (open: the first point is not repeated) into road-edge pieces of at most
/// [`ROAD_EDGE_MAX_LENGTH`]. The ring is closed by appending its first point; every segment longer than
/// the maximum is first split into equal parts; then pieces are grown greedily from the ring's first
/// point, whole segments at a time, and each piece starts where the previous one ended.
///
/// Idempotent: cutting the ring rebuilt from the pieces (each piece's last point dropped) gives the same
/// pieces, because that ring is the densified ring, in which no segment is too long any more.
pub fn cut_ring(ring: &[Point]) -> Vec<Vec<Point>> {
    let Some(first) = ring.first() else {
        return Vec::new();
    };
    let mut closed: Vec<Point> = Vec::with_capacity(ring.len() + 1);
    closed.extend_from_slice(ring);
    closed.push(*first);

    let mut dense = Vec::with_capacity(closed.len());
    dense.push(*first);
    for w in closed.windows(2) {
        let k = parts_of(dist2(&w[0], &w[1]));
        dense.extend((1..k).map(|m| cut_point(&w[0], &w[1], k, m)));
        dense.push(w[1]);
    }

    let limit = ROAD_EDGE_MAX_LENGTH * (1.0 + LENGTH_SLACK);
    let mut pieces = Vec::new();
    let mut piece = vec![dense[0]];
    let mut length = 0.0;
    for w in dense.windows(2) {
        let segment = dist2(&w[0], &w[1]);
        if piece.len() > 1 && length + segment > limit {
            pieces.push(std::mem::replace(&mut piece, vec![w[0]]));
            length = 0.0;
        }
        piece.push(w[1]);
        length += segment;
    }
    pieces.push(piece);
    pieces
}

/// The inverse of [`cut_ring`]: joins the pieces (dropping each piece's last point) and removes the
/// points that cutting inserted into long segments, so that the original ring comes back exactly,
/// starting at the same point.
///
/// A run a, p₁ … pₖ₋₁, b is taken for a cut segment when a→b is too long, `k` is the number of parts
/// [`cut_ring`] would cut it into and every pᵢ equals, bit for bit, the point it would insert. A ring that
/// already held such points (exactly collinear and exactly equally spaced) loses them: the geometry is
/// unchanged and cutting the result gives the same pieces again.
pub fn uncut_ring<'a>(pieces: impl IntoIterator<Item = &'a [Point]>) -> Vec<Point> {
    let mut closed: Vec<Point> = Vec::new();
    for piece in pieces {
        if let Some((_, head)) = piece.split_last() {
            closed.extend_from_slice(head);
        }
    }
    let Some(first) = closed.first().copied() else {
        return Vec::new();
    };
    closed.push(first);

    let mut ring = Vec::with_capacity(closed.len());
    ring.push(first);
    let mut i = 0;
    while i + 1 < closed.len() {
        let step = longest_cut_run(&closed, i).unwrap_or(1);
        i += step;
        if i + 1 < closed.len() {
            ring.push(closed[i]);
        }
    }
    ring
}

/// The largest `k` such that `points[i..=i + k]` is a segment cut by [`cut_ring`] into `k` parts.
fn longest_cut_run(points: &[Point], i: usize) -> Option<usize> {
    let a = &points[i];
    let p1 = points.get(i + 1)?;
    let step = (p1.x - a.x, p1.y - a.y);
    let part = step.0.hypot(step.1);
    if part <= 0.0 || part * 2.0 <= ROAD_EDGE_MAX_LENGTH * (1.0 - LENGTH_SLACK) {
        // Parts of a cut segment are longer than half the maximum.
        return None;
    }
    let mut best = None;
    for k in 2..points.len() - i {
        let b = &points[i + k];
        // Every point of a longer run lies near a + k·(p₁ − a); stop at the first that does not.
        let (ex, ey) = (a.x + k as f64 * step.0, a.y + k as f64 * step.1);
        if (b.x - ex).hypot(b.y - ey) > 1e-6 * (1.0 + k as f64 * part) {
            break;
        }
        if parts_of(dist2(a, b)) == k && (1..k).all(|m| points[i + m] == cut_point(a, b, k, m)) {
            best = Some(k);
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(x: f64, y: f64) -> Point {
        Point::new(x, y)
    }

    fn length(piece: &[Point]) -> f64 {
        piece.windows(2).map(|w| dist2(&w[0], &w[1])).sum()
    }

    fn rebuilt(pieces: &[Vec<Point>]) -> Vec<Point> {
        pieces
            .iter()
            .flat_map(|piece| piece[..piece.len() - 1].iter().copied())
            .collect()
    }

    #[test]
    fn resampling_spaces_points_equally_by_arc_length() {
        // An L of total length 10: 4 m along x, then 6 m along y.
        let line = [p(0.0, 0.0), p(4.0, 0.0), p(4.0, 6.0)];
        let r = resample(&line, 6);
        let expected = [
            p(0.0, 0.0),
            p(2.0, 0.0),
            p(4.0, 0.0),
            p(4.0, 2.0),
            p(4.0, 4.0),
            p(4.0, 6.0),
        ];
        assert_eq!(r.len(), 6);
        for (got, want) in r.iter().zip(&expected) {
            assert!(dist3(got, want) < 1e-12, "{got:?} != {want:?}");
        }
        // A zero-length first segment does not produce NaN.
        let r = resample(&[p(1.0, 1.0), p(1.0, 1.0), p(3.0, 1.0)], 3);
        assert_eq!(r, vec![p(1.0, 1.0), p(2.0, 1.0), p(3.0, 1.0)]);
    }

    #[test]
    fn derived_centerline_averages_boundaries_resampled_to_ten_points() {
        // A 9 m lane 4 m wide; the left boundary has a vertex in the middle, the right one has none, so
        // the two boundaries only line up after resampling. Expected: y = 2, x = 0, 1, …, 9, z averaged.
        let left = [
            Point {
                x: 0.0,
                y: 4.0,
                z: 1.0,
            },
            Point {
                x: 3.0,
                y: 4.0,
                z: 1.0,
            },
            Point {
                x: 9.0,
                y: 4.0,
                z: 1.0,
            },
        ];
        let right = [p(0.0, 0.0), p(9.0, 0.0)];
        let c = derive_centerline(&left, &right);
        assert_eq!(c.len(), DERIVED_CENTERLINE_POINTS);
        for (i, q) in c.iter().enumerate() {
            let want = Point {
                x: i as f64,
                y: 2.0,
                z: 0.5,
            };
            assert!(dist3(q, &want) < 1e-12, "point {i}: {q:?}");
        }
        // Cul-de-sac: one boundary is a single point; the centerline pivots around it.
        let c = derive_centerline(&[p(0.0, 0.0)], &[p(2.0, 2.0), p(4.0, 0.0), p(2.0, -2.0)]);
        assert_eq!(c, vec![p(1.0, 1.0), p(2.0, 0.0), p(1.0, -1.0)]);
    }

    #[test]
    fn ring_pieces_are_short_contiguous_and_start_at_the_ring_start() {
        // A 50 × 8 m rectangle with an extra vertex: the 50 m sides must be subdivided.
        let ring = [
            p(0.0, 0.0),
            p(50.0, 0.0),
            p(50.0, 8.0),
            p(5.0, 8.0),
            p(0.0, 8.0),
        ];
        let pieces = cut_ring(&ring);
        assert_eq!(pieces[0][0], ring[0]);
        assert_eq!(*pieces.last().unwrap().last().unwrap(), ring[0]);
        for w in pieces.windows(2) {
            assert_eq!(w[0].last(), w[1].first());
        }
        for piece in &pieces {
            assert!(piece.len() >= 2);
            assert!(length(piece) <= ROAD_EDGE_MAX_LENGTH + 1e-9, "{piece:?}");
        }
        let total: f64 = pieces.iter().map(|x| length(x)).sum();
        assert!((total - 116.0).abs() < 1e-9);
        // The first side is cut into 3 equal parts of 16.67 m, each its own piece.
        assert_eq!(pieces[0].len(), 2);
        assert!((pieces[0][1].x - 50.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn cutting_is_idempotent_and_uncut_restores_the_ring() {
        let rings = [
            vec![
                p(0.0, 0.0),
                p(50.0, 0.0),
                p(50.0, 8.0),
                p(5.0, 8.0),
                p(0.0, 8.0),
            ],
            // Exactly 40 m: 2 parts of exactly 20 m, which must not be cut again.
            vec![p(0.0, 0.0), p(40.0, 0.0), p(40.0, 3.0)],
            // Many short segments and one very long closing segment.
            (0..30)
                .map(|i| p(1000.0 + i as f64 * 1.3, 2000.0 + (i as f64 * 0.7).sin()))
                .chain([p(1010.0, 2300.0)])
                .collect(),
            vec![p(3.0, 4.0)],
        ];
        for ring in &rings {
            let pieces = cut_ring(ring);
            assert_eq!(cut_ring(&rebuilt(&pieces)), pieces, "ring {ring:?}");
            assert_eq!(
                &uncut_ring(pieces.iter().map(Vec::as_slice)),
                ring,
                "ring {ring:?}"
            );
        }
        assert!(cut_ring(&[]).is_empty());
        assert!(uncut_ring(std::iter::empty()).is_empty());
    }

    #[test]
    fn uncut_keeps_collinear_vertices_unless_they_sit_exactly_at_cut_positions() {
        // Collinear but not where cutting 0 → 30 would put a point: kept.
        let ring = [p(0.0, 0.0), p(12.0, 0.0), p(30.0, 0.0), p(30.0, 5.0)];
        let pieces = cut_ring(&ring);
        assert_eq!(uncut_ring(pieces.iter().map(Vec::as_slice)), ring);
        // Exactly the midpoint of a 30 m segment: indistinguishable from a cut point, so it is dropped;
        // the geometry and the pieces are unchanged.
        let ring = [p(0.0, 0.0), p(15.0, 0.0), p(30.0, 0.0), p(30.0, 5.0)];
        let pieces = cut_ring(&ring);
        let back = uncut_ring(pieces.iter().map(Vec::as_slice));
        assert_eq!(back, [p(0.0, 0.0), p(30.0, 0.0), p(30.0, 5.0)]);
        assert_eq!(cut_ring(&back), pieces);
    }
}
