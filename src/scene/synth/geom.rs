//! Plane geometry for the synthetic world: vectors, arc-length parametrised polylines, road reference
//! lines (straight or circular arcs), Bézier curves and the segment/polygon tests the rule checker uses.

use std::ops::{Add, Mul, Sub};

use crate::scene::Point;

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct V2 {
    pub x: f64,
    pub y: f64,
}

impl V2 {
    pub fn new(x: f64, y: f64) -> Self {
        V2 { x, y }
    }

    pub fn from_angle(theta: f64) -> Self {
        V2::new(theta.cos(), theta.sin())
    }

    pub fn dot(self, o: V2) -> f64 {
        self.x * o.x + self.y * o.y
    }

    /// z-component of the 3-D cross product: > 0 when `o` lies counter-clockwise of `self`.
    pub fn cross(self, o: V2) -> f64 {
        self.x * o.y - self.y * o.x
    }

    pub fn norm(self) -> f64 {
        self.x.hypot(self.y)
    }

    /// The vector turned 90° counter-clockwise (the left normal of a direction).
    pub fn left(self) -> V2 {
        V2::new(-self.y, self.x)
    }

    pub fn angle(self) -> f64 {
        self.y.atan2(self.x)
    }

    pub fn to_point(self) -> Point {
        Point::new(self.x, self.y)
    }

    pub fn of(p: &Point) -> V2 {
        V2::new(p.x, p.y)
    }
}

impl Add for V2 {
    type Output = V2;
    fn add(self, o: V2) -> V2 {
        V2::new(self.x + o.x, self.y + o.y)
    }
}

impl Sub for V2 {
    type Output = V2;
    fn sub(self, o: V2) -> V2 {
        V2::new(self.x - o.x, self.y - o.y)
    }
}

impl Mul<f64> for V2 {
    type Output = V2;
    fn mul(self, k: f64) -> V2 {
        V2::new(self.x * k, self.y * k)
    }
}

/// Wraps an angle into (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let w = a.rem_euclid(std::f64::consts::TAU);
    if w > std::f64::consts::PI {
        w - std::f64::consts::TAU
    } else {
        w
    }
}

/// A polyline with cumulative arc length, for constant-time-ish lookup of a point at a distance.
#[derive(Clone, Debug)]
pub struct Polyline {
    pub pts: Vec<V2>,
    cum: Vec<f64>,
}

impl Polyline {
    /// `pts` needs at least two points; repeated points are tolerated (zero-length pieces).
    pub fn new(pts: Vec<V2>) -> Self {
        let mut cum = Vec::with_capacity(pts.len());
        let mut total = 0.0;
        cum.push(0.0);
        for w in pts.windows(2) {
            total += (w[1] - w[0]).norm();
            cum.push(total);
        }
        Polyline { pts, cum }
    }

    pub fn length(&self) -> f64 {
        self.cum.last().copied().unwrap_or(0.0)
    }

    /// Position and unit tangent at arc length `d` (clamped; beyond the ends the polyline is extended
    /// along its end tangents so a vehicle that overshoots by a step still gets a sensible pose).
    pub fn pose(&self, d: f64) -> (V2, V2) {
        let n = self.pts.len();
        let i = match self.cum.binary_search_by(|c| c.total_cmp(&d)) {
            Ok(i) => i.min(n - 2),
            Err(i) => i.saturating_sub(1).min(n - 2),
        };
        let a = self.pts[i];
        let b = self.pts[i + 1];
        let seg = self.cum[i + 1] - self.cum[i];
        let t = if seg > 1e-9 {
            (b - a) * (1.0 / seg)
        } else {
            V2::new(1.0, 0.0)
        };
        (a + t * (d - self.cum[i]), t)
    }
}

/// Resamples a polyline at (nearly) uniform arc length, at most `spacing` apart, keeping both ends.
pub fn resample(pts: &[V2], spacing: f64) -> Vec<V2> {
    let line = Polyline::new(pts.to_vec());
    let len = line.length();
    let n = ((len / spacing).ceil() as usize).max(1);
    (0..=n)
        .map(|k| line.pose(len * k as f64 / n as f64).0)
        .collect()
}

/// Cubic Bézier curve through `n` + 1 parameter samples.
pub fn bezier(p0: V2, p1: V2, p2: V2, p3: V2, n: usize) -> Vec<V2> {
    (0..=n)
        .map(|k| {
            let t = k as f64 / n as f64;
            let u = 1.0 - t;
            p0 * (u * u * u) + p1 * (3.0 * u * u * t) + p2 * (3.0 * u * t * t) + p3 * (t * t * t)
        })
        .collect()
}

/// Offsets a polyline sideways by `u` (positive = left of its direction), using per-vertex normals.
pub fn offset(pts: &[V2], u: f64) -> Vec<V2> {
    let n = pts.len();
    (0..n)
        .map(|i| {
            let a = pts[i.saturating_sub(1)];
            let b = pts[(i + 1).min(n - 1)];
            let d = b - a;
            let len = d.norm().max(1e-9);
            pts[i] + d.left() * (u / len)
        })
        .collect()
}

/// A road's reference line: a straight line or a circular arc of constant curvature `kappa`.
#[derive(Clone, Copy, Debug)]
pub struct RefLine {
    pub origin: V2,
    pub heading: f64,
    pub kappa: f64,
    pub length: f64,
}

impl RefLine {
    /// Point and unit tangent at arc length `s`.
    pub fn pose(&self, s: f64) -> (V2, V2) {
        let th = self.heading + self.kappa * s;
        let p = if self.kappa.abs() < 1e-9 {
            self.origin + V2::from_angle(self.heading) * s
        } else {
            let k = self.kappa;
            self.origin
                + V2::new(
                    (th.sin() - self.heading.sin()) / k,
                    (self.heading.cos() - th.cos()) / k,
                )
        };
        (p, V2::from_angle(th))
    }

    /// The point at arc length `s`, offset `u` to the left.
    pub fn at(&self, s: f64, u: f64) -> V2 {
        let (p, t) = self.pose(s);
        p + t.left() * u
    }

    /// Arc-length scale of the offset curve at `u` relative to the reference line.
    pub fn scale(&self, u: f64) -> f64 {
        1.0 - self.kappa * u
    }
}

/// Whether segments ab and cd cross (touching counts; collinear overlaps do not).
pub fn segments_cross(a: V2, b: V2, c: V2, d: V2) -> bool {
    let d1 = (b - a).cross(c - a);
    let d2 = (b - a).cross(d - a);
    let d3 = (d - c).cross(a - c);
    let d4 = (d - c).cross(b - c);
    d1 * d2 <= 0.0 && d3 * d4 <= 0.0 && !(d1 == 0.0 && d2 == 0.0)
}

/// Even-odd point-in-polygon test against an open ring (the reference for the rule checker's banded one).
#[cfg(test)]
pub fn point_in_ring(p: V2, ring: &[V2]) -> bool {
    let mut inside = false;
    let n = ring.len();
    for i in 0..n {
        let a = ring[i];
        let b = ring[(i + 1) % n];
        if (a.y > p.y) != (b.y > p.y) {
            let x = a.x + (p.y - a.y) * (b.x - a.x) / (b.y - a.y);
            if p.x < x {
                inside = !inside;
            }
        }
    }
    inside
}

/// Signed area of an open ring (> 0 when counter-clockwise).
#[cfg(test)]
pub fn ring_area(ring: &[V2]) -> f64 {
    let n = ring.len();
    (0..n)
        .map(|i| ring[i].cross(ring[(i + 1) % n]))
        .sum::<f64>()
        / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arcs_have_the_requested_length_and_curvature() {
        let r = RefLine {
            origin: V2::new(1.0, 2.0),
            heading: 0.3,
            kappa: 1.0 / 50.0,
            length: 100.0,
        };
        let pts: Vec<V2> = (0..=1000).map(|k| r.at(k as f64 * 0.1, 0.0)).collect();
        let len = Polyline::new(pts).length();
        assert!((len - 100.0).abs() < 1e-3, "{len}");
        // Offset curve of an arc: length scales by 1 − κu.
        let pts: Vec<V2> = (0..=1000).map(|k| r.at(k as f64 * 0.1, 5.0)).collect();
        let len = Polyline::new(pts).length();
        assert!((len - 100.0 * r.scale(5.0)).abs() < 1e-2, "{len}");
        let (_, t) = r.pose(50.0);
        assert!((t.angle() - (0.3 + 1.0)).abs() < 1e-9);
    }

    #[test]
    fn polygon_and_segment_tests() {
        let sq = [
            V2::new(0.0, 0.0),
            V2::new(2.0, 0.0),
            V2::new(2.0, 2.0),
            V2::new(0.0, 2.0),
        ];
        assert!(point_in_ring(V2::new(1.0, 1.0), &sq));
        assert!(!point_in_ring(V2::new(3.0, 1.0), &sq));
        assert!(ring_area(&sq) > 0.0);
        let o = V2::new(0.0, 0.0);
        assert!(segments_cross(
            o,
            V2::new(2.0, 2.0),
            V2::new(0.0, 2.0),
            V2::new(2.0, 0.0)
        ));
        assert!(!segments_cross(
            o,
            V2::new(1.0, 0.0),
            V2::new(0.0, 1.0),
            V2::new(1.0, 1.0)
        ));
        let line = Polyline::new(vec![o, V2::new(3.0, 4.0), V2::new(3.0, 10.0)]);
        assert_eq!(line.length(), 11.0);
        let (p, t) = line.pose(8.0);
        assert!((p.y - 7.0).abs() < 1e-12 && (t.y - 1.0).abs() < 1e-12);
        assert_eq!(resample(&line.pts, 1.5).len(), 9);
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
    }
}
