//! Polylines in the recentred frame (f64, metres) and the two resampling rules QCNet's preprocessing
//! takes from the av2 map API (`interp_arc`, `compute_midpoint_line`), with their degenerate cases made
//! NaN-free.

/// A vertex relative to the scene origin: x, y (recentred) and z (as stored; only the crosswalk
/// resampling rule reads it, because the reference measures those lengths in 3-D).
pub type Vertex = [f64; 3];

/// `t` points spaced evenly in (3-D chordal) arc length along `points`, end points included, following
/// av2's `interp_arc` bin for bin. Where the reference would divide by zero (a polyline of zero length,
/// a zero-length segment at the end) the point falls on the segment start instead of becoming NaN.
pub fn interp_arc(t: usize, points: &[Vertex]) -> Vec<Vertex> {
    let n = points.len();
    if n == 0 || t == 0 {
        return Vec::new();
    }
    let chord: Vec<f64> = points
        .windows(2)
        .map(|w| {
            let d = [w[1][0] - w[0][0], w[1][1] - w[0][1], w[1][2] - w[0][2]];
            (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
        })
        .collect();
    let total: f64 = chord.iter().sum();
    if n == 1 || total <= 0.0 {
        return vec![points[0]; t];
    }
    let mut cumarc = Vec::with_capacity(n);
    cumarc.push(0.0);
    let mut acc = 0.0;
    for c in &chord {
        acc += c / total;
        cumarc.push(acc);
    }
    (0..t)
        .map(|i| {
            let x = if t == 1 {
                0.0
            } else if i + 1 == t {
                1.0
            } else {
                i as f64 / (t - 1) as f64
            };
            // np.digitize(x, cumarc): the number of bin edges ≤ x, then clamped to a real segment.
            let mut bin = cumarc.partition_point(|&c| c <= x);
            if bin == 0 || x <= 0.0 {
                bin = 1;
            }
            if bin >= n || x >= 1.0 {
                bin = n - 1;
            }
            let seg = chord[bin - 1] / total;
            let s = if seg > 0.0 {
                (x - cumarc[bin - 1]) / seg
            } else {
                0.0
            };
            let a = points[bin - 1];
            let b = points[bin];
            [
                a[0] + (b[0] - a[0]) * s,
                a[1] + (b[1] - a[1]) * s,
                a[2] + (b[2] - a[2]) * s,
            ]
        })
        .collect()
}

/// av2's `compute_midpoint_line`: both boundaries resampled to `n` points, then averaged.
pub fn midpoint_line(left: &[Vertex], right: &[Vertex], n: usize) -> Vec<Vertex> {
    let l = interp_arc(n, left);
    let r = interp_arc(n, right);
    l.iter()
        .zip(&r)
        .map(|(a, b)| {
            [
                (a[0] + b[0]) / 2.0,
                (a[1] + b[1]) / 2.0,
                (a[2] + b[2]) / 2.0,
            ]
        })
        .collect()
}

/// One polyline segment as a map point: start, heading and 2-D length. A zero-length segment (repeated
/// vertex) gets heading 0 (atan2(0, 0)) and length 0; it is kept, as the reference keeps it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Segment {
    /// Start and orientation are f64: edge features are differences of them (see
    /// [`SceneFeatures`](super::SceneFeatures)).
    pub start: [f64; 2],
    pub orientation: f64,
    pub magnitude: f32,
}

/// The segments of a polyline, walked forwards or backwards (a reversed segment is the negated
/// original: heading + π, same length).
pub fn segments(vertices: &[Vertex], reversed: bool) -> impl Iterator<Item = Segment> + '_ {
    let n = vertices.len();
    (0..n.saturating_sub(1)).map(move |i| {
        let (a, b) = if reversed {
            (vertices[n - 1 - i], vertices[n - 2 - i])
        } else {
            (vertices[i], vertices[i + 1])
        };
        let dx = b[0] - a[0];
        let dy = b[1] - a[1];
        Segment {
            start: [a[0], a[1]],
            orientation: dy.atan2(dx),
            magnitude: dx.hypot(dy) as f32,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interp_arc_spaces_points_evenly_in_arc_length() {
        let line = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 3.0, 0.0]];
        let p = interp_arc(5, &line);
        assert_eq!(p.len(), 5);
        let expect = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [1.0, 2.0], [1.0, 3.0]];
        for (a, e) in p.iter().zip(expect) {
            assert!(
                (a[0] - e[0]).abs() < 1e-12 && (a[1] - e[1]).abs() < 1e-12,
                "{a:?}"
            );
        }
    }

    #[test]
    fn degenerate_polylines_give_finite_points() {
        let same = [[2.0, 3.0, 0.0], [2.0, 3.0, 0.0]];
        assert_eq!(interp_arc(3, &same), vec![[2.0, 3.0, 0.0]; 3]);
        let tail = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let p = interp_arc(4, &tail);
        assert!(p.iter().flatten().all(|v| v.is_finite()));
        assert_eq!(p[3], [1.0, 0.0, 0.0]);
        let s: Vec<_> = segments(&same, false).collect();
        assert_eq!(s[0].orientation, 0.0);
        assert_eq!(s[0].magnitude, 0.0);
    }

    #[test]
    fn midpoint_line_averages_the_resampled_boundaries() {
        let left = [[0.0, 1.0, 0.0], [4.0, 1.0, 0.0]];
        let right = [[0.0, -1.0, 0.0], [2.0, -1.0, 0.0], [4.0, -1.0, 0.0]];
        let m = midpoint_line(&left, &right, 3);
        assert_eq!(m, vec![[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [4.0, 0.0, 0.0]]);
    }

    #[test]
    fn reversed_segments_negate_the_vectors() {
        let line = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 2.0, 0.0]];
        let back: Vec<_> = segments(&line, true).collect();
        assert_eq!(back[0].start, [1.0, 2.0]);
        assert!((back[0].orientation + std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert_eq!(back[1].magnitude, 1.0);
        assert!((back[1].orientation.abs() - std::f64::consts::PI).abs() < 1e-12);
    }
}
