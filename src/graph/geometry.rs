//! The geometry helpers of MODEL.md §2.1. Every relative feature of every edge set is built from
//! these, so the conventions (wrap range, atan2 argument order, [`Angles`]) live here once.
//!
//! Positions and headings are f64 and every feature is computed in f64 and cast to f32 at the end:
//! an offset of a few millimetres (a parked agent's steps, near-coincident map vertices) formed in
//! f32 from positions hundreds of metres from the origin would point in a direction that depends on
//! where the scene lies, and f32 headings (~2.4e-7 rad of rounding) would move exact half turns
//! (below) across ±π. On the reference's own f32 inputs (the golden fixture, widened to f64) the f64
//! offset of two f32 positions is the exact difference, which is what torch's f32 subtraction gives
//! for nearby points.

use crate::kernels::simd::avx2_dispatch;
use std::f32::consts::PI;

/// How an edge's two angle features (the offset's direction in the destination's frame, the heading
/// difference) are written where they are ill-defined or sit on their ±π discontinuity.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Angles {
    /// The same features wherever the scene lies (DESIGN invariant 1); what
    /// [`SceneInputs::build`](super::SceneInputs::build) writes. Everything in f64; an offset shorter
    /// than [`TINY_OFFSET`] has direction +0 (its direction is rounding noise: f64 vertices resampled
    /// onto one another can land 1e-8 m apart), and an angle within [`ANGLE_CUT`] below +π is
    /// written as its −π equivalent ([`off_the_cut`]). Real maps produce exact ±π values — a
    /// crosswalk against its reversed twin, the collinear vertices behind a point — and rounding
    /// puts each on the +π side in one frame and on the −π side in a rotated one, which the Fourier
    /// embedding sees as different inputs.
    #[default]
    Invariant,
    /// The reference's values bit for bit, for the parity tests against its outputs: the heading
    /// difference op by op in f32 ([`wrap_angle`]), a zero offset's direction ±0 (the sign following
    /// the destination's heading; the reference sums the dot product from +0.0, see
    /// [`angle_between`], so it has no ±π case), and an angle on the cut on whichever side its
    /// rounding gives — in the reference that depends on its f32 city coordinates.
    Reference,
}

/// Offsets shorter than this (metres) have no meaningful direction: under [`Angles::Invariant`]
/// their angle is +0. Far above the f64 rounding of positions at city scale (~2e-12 m), far below
/// any real distance between map vertices or agents.
pub const TINY_OFFSET: f64 = 1e-6;

/// Under [`Angles::Invariant`], angles in (π − ANGLE_CUT, π] are written as their −π equivalent.
/// Far above the f64 rounding of an exact half turn (~1e-15 rad), so that it lands next to −π in
/// every frame; far below the spacing of real values, so that none sits on the cut by chance (the
/// offsets of t2t edges cluster near π: an agent's past positions lie behind it).
pub const ANGLE_CUT: f64 = 1e-9;

/// `angle` (in [−π, π]) moved off the +π side of the cut: values within [`ANGLE_CUT`] of +π become
/// `angle − 2π`, the same direction just below −π.
pub fn off_the_cut(angle: f64) -> f64 {
    use std::f64::consts::PI;
    if angle > PI - ANGLE_CUT {
        angle - 2.0 * PI
    } else {
        angle
    }
}

/// The reference's `wrap_angle` op by op in f32: −π + ((a + π) mod 2π) with torch's floor modulo
/// (`fmod`, plus 2π when negative). Nominally [−π, π); rounding can give exactly π, as in the
/// reference — a heading difference within an ulp of ±π (a crosswalk against its reversed twin) must
/// land on the same side as there, so nothing here is "tidied". The hot case (a + π already in
/// [0, 2π)) skips the `fmod`, which would return it unchanged.
pub fn wrap_angle(angle: f32) -> f32 {
    let tau = 2.0 * PI;
    let x = angle + PI;
    let m = if (0.0..tau).contains(&x) {
        x
    } else {
        x.rem_euclid(tau)
    };
    -PI + m
}

/// [`wrap_angle`] in f64: −π + ((a + π) mod 2π), in [−π, π]; the common case (a + π already in
/// [0, 2π)) skips the slow `rem_euclid`.
pub fn wrap_angle_f64(angle: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    let x = angle + PI;
    let m = if (0.0..TAU).contains(&x) {
        x
    } else {
        x.rem_euclid(TAU)
    };
    -PI + m
}

/// Signed angle from vector `ctr` to vector `nbr`: atan2(cross, dot), never NaN. The dot product is
/// summed from +0.0, as torch's reduction in the reference does: for a zero `nbr` both products can be
/// −0, and a plain sum would give dot = −0 and an angle of ±π; from +0.0 it is +0 and the angle 0.
pub fn angle_between(ctr: [f64; 2], nbr: [f64; 2]) -> f64 {
    let (cross, dot) = cross_dot(ctr, nbr);
    cross.atan2(dot)
}

/// (cross, dot) of [`angle_between`], the dot product summed from +0.0.
fn cross_dot(ctr: [f64; 2], nbr: [f64; 2]) -> (f64, f64) {
    let cross = ctr[0] * nbr[1] - ctr[1] * nbr[0];
    let dot = 0.0 + ctr[0] * nbr[0] + ctr[1] * nbr[1];
    (cross, dot)
}

/// `y.atan2(x)` to within a few f64 ulps (Cephes' `atan`: a rational function on a reduced
/// argument), inlined: libm's `atan2` was half of a prepare thread's time (BENCHMARKS.md §2–7e).
/// The ±π side is libm's: the half turn is formed as `π − atan(|y/x|)` with the reduced `atan`
/// accurate relative to its argument, so an exact half turn (`y` ±0 or within rounding of 0, `x` < 0)
/// lands within ~1e-15 rad of ±π on the side of `y`'s sign, which is what [`off_the_cut`] needs.
/// Zero and non-finite arguments go to libm (their signed-zero cases are its definition).
pub fn atan2(y: f64, x: f64) -> f64 {
    if !(y.is_finite() && x.is_finite()) || (y == 0.0 && x == 0.0) {
        return y.atan2(x);
    }
    atan2_finite(y, x)
}

/// [`atan2`] for finite arguments, not both zero: branch-free (selects rather than branches around
/// one division: the octant of an edge's direction is random, so branches would mispredict), so
/// that [`relatives`]' pass vectorises it.
#[inline(always)]
fn atan2_finite(y: f64, x: f64) -> f64 {
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};
    // tan(3π/8) and the low bits of π/2 that the reduced forms add back (Cephes `atan.c`).
    const T3P8: f64 = 2.414_213_562_373_095;
    const MOREBITS: f64 = 6.123_233_995_736_766e-17;
    let (a, b) = (y.abs(), x.abs());
    // atan(a / b) = base + atan(t), with t = num / den.
    let (big, mid) = (a > T3P8 * b, a > 0.66 * b);
    let num = if big {
        -b
    } else if mid {
        a - b
    } else {
        a
    };
    let den = if big {
        a
    } else if mid {
        a + b
    } else {
        b
    };
    let base = if big {
        FRAC_PI_2
    } else if mid {
        FRAC_PI_4
    } else {
        0.0
    };
    let more = if big {
        MOREBITS
    } else if mid {
        0.5 * MOREBITS
    } else {
        0.0
    };
    let t = num / den;
    let z = t * t;
    let p = (((-8.750_608_600_031_904e-1 * z - 1.615_753_718_733_365e1) * z
        - 7.500_855_792_314_705e1)
        * z
        - 1.228_866_684_490_136e2)
        * z
        - 6.485_021_904_942_025e1;
    let q = ((((z + 2.485_846_490_142_306e1) * z + 1.650_270_098_316_988_5e2) * z
        + 4.328_810_604_912_903e2)
        * z
        + 4.853_903_996_359_137e2)
        * z
        + 1.945_506_571_482_614e2;
    let r = base + (t + t * (z * p / q) + more);
    let r = if x.is_sign_negative() { PI - r } else { r };
    // r ≥ 0: the result takes y's sign, −0 included (atan2(−0, −1) = −π).
    r.copysign(y)
}

/// The unit vector of a heading.
pub fn heading_vector(heading: f64) -> [f64; 2] {
    let (sin, cos) = heading.sin_cos();
    [cos, sin]
}

/// A node's position and heading, with the heading's unit vector computed once (every edge into the
/// node needs it).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub pos: [f64; 2],
    pub heading: f64,
    pub dir: [f64; 2],
}

impl Pose {
    pub fn new(pos: [f64; 2], heading: f64) -> Pose {
        Pose {
            pos,
            heading,
            dir: heading_vector(heading),
        }
    }
}

/// The 3 relative features shared by every spatial edge set, for a message from `src` to `dst`:
/// [|p_src − p_dst|, angle of (p_src − p_dst) in the destination's heading frame,
/// wrap(ψ_src − ψ_dst)], in the convention `angles`.
pub fn relative(src: &Pose, dst: &Pose, angles: Angles) -> [f32; 3] {
    let d = [src.pos[0] - dst.pos[0], src.pos[1] - dst.pos[1]];
    // Not `hypot` (twice the cost, and map-scale offsets cannot overflow).
    let dist = (d[0] * d[0] + d[1] * d[1]).sqrt();
    match angles {
        Angles::Reference => [
            dist as f32,
            angle_between(dst.dir, d) as f32,
            wrap_angle(src.heading as f32 - dst.heading as f32),
        ],
        Angles::Invariant => {
            let angle = if dist < TINY_OFFSET {
                0.0
            } else {
                // The inlined `atan2` (the reference's values stay libm's, above).
                let (cross, dot) = cross_dot(dst.dir, d);
                off_the_cut(atan2(cross, dot))
            };
            let turn = off_the_cut(wrap_angle_f64(src.heading - dst.heading));
            [dist as f32, angle as f32, turn as f32]
        }
    }
}

/// Edges per pass of [`relatives`]' vector kernel (two AVX2 vectors of f64).
const LANES: usize = 8;

/// [`relative`] of `n` edges, edge `i` from `edge(i) = (src, dst)`, bit for bit. Under
/// [`Angles::Invariant`] the edges go [`LANES`] at a time through one branch-free pass (the square
/// root, [`atan2`]'s reduced form and the heading wrap as vector selects): one edge at a time, the
/// square root and the two divisions of each edge ran back to back and were 40 % of a serving
/// prepare (perf, BENCHMARKS.md §2–7j). The pass computes the same operations in the same order as
/// the scalar path (Rust never contracts them into FMAs), and any edge off its regular case (an offset
/// under [`TINY_OFFSET`], a non-finite value, a heading difference outside (−3π, 3π)) is redone by
/// [`relative`] itself.
pub fn relatives(n: usize, edge: impl Fn(usize) -> (Pose, Pose), angles: Angles) -> Vec<[f32; 3]> {
    if angles == Angles::Reference {
        return (0..n)
            .map(|i| {
                let (s, d) = edge(i);
                relative(&s, &d, angles)
            })
            .collect();
    }
    let mut out = Vec::with_capacity(n);
    let mut lanes = Lanes::default();
    let mut res = LaneResults::default();
    for first in (0..n).step_by(LANES) {
        let len = LANES.min(n - first);
        for l in 0..LANES {
            // Lanes past the end repeat the chunk's first edge (computed, not read).
            let (s, d) = edge(first + if l < len { l } else { 0 });
            lanes.dx[l] = s.pos[0] - d.pos[0];
            lanes.dy[l] = s.pos[1] - d.pos[1];
            lanes.ux[l] = d.dir[0];
            lanes.uy[l] = d.dir[1];
            lanes.turn[l] = s.heading - d.heading;
        }
        relative_lanes(&lanes, &mut res);
        for l in 0..len {
            out.push(if res.regular[l] {
                [res.dist[l], res.angle[l], res.turn[l]]
            } else {
                let (s, d) = edge(first + l);
                relative(&s, &d, angles)
            });
        }
    }
    out
}

/// One pass of [`relatives`]: the offset (dx, dy), the destination's heading vector (ux, uy) and the
/// heading difference, per lane.
#[derive(Default)]
struct Lanes {
    dx: [f64; LANES],
    dy: [f64; LANES],
    ux: [f64; LANES],
    uy: [f64; LANES],
    turn: [f64; LANES],
}

#[derive(Default)]
struct LaneResults {
    dist: [f32; LANES],
    angle: [f32; LANES],
    turn: [f32; LANES],
    /// Whether the lane is in the case the pass computes exactly as [`relative`] does.
    regular: [bool; LANES],
}

avx2_dispatch! {
    /// [`relative`]'s [`Angles::Invariant`] features for every lane with an offset of at least
    /// [`TINY_OFFSET`] and finite values: [`atan2_finite`], and [`wrap_angle_f64`] with its
    /// `rem_euclid` written out for x = a + π in (−2π, 4π) (x + 2π, or x − 2π, exact there).
    fn relative_lanes(l: &Lanes, out: &mut LaneResults) {
        use std::f64::consts::{PI, TAU};
        for i in 0..LANES {
            let (dx, dy, ux, uy) = (l.dx[i], l.dy[i], l.ux[i], l.uy[i]);
            let dist = (dx * dx + dy * dy).sqrt();
            let (y, x) = cross_dot([ux, uy], [dx, dy]);
            let angle = off_the_cut(atan2_finite(y, x));
            let h = l.turn[i] + PI;
            let m = if h < 0.0 {
                h + TAU
            } else if h >= TAU {
                h - TAU
            } else {
                h
            };
            let turn = off_the_cut(-PI + m);
            out.dist[i] = dist as f32;
            out.angle[i] = angle as f32;
            out.turn[i] = turn as f32;
            // NaN fails every comparison, so a non-finite lane is irregular.
            out.regular[i] =
                dist >= TINY_OFFSET && y.abs() < f64::INFINITY && x.abs() < f64::INFINITY && h > -TAU && h < 2.0 * TAU;
        }
    }
}

/// Squared 2-D distance (the radius tests compare it with r², strictly, like the reference).
pub fn dist2(a: [f64; 2], b: [f64; 2]) -> f64 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    dx * dx + dy * dy
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_stays_in_half_open_range() {
        assert_eq!(wrap_angle(PI), -PI);
        assert_eq!(wrap_angle(-PI), -PI);
        assert!((wrap_angle(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-6);
        assert!((wrap_angle(-7.0) - (-7.0 + 2.0 * PI)).abs() < 1e-5);
        assert!((wrap_angle(20.0) - (20.0 - 6.0 * PI)).abs() < 1e-5);
        assert!((wrap_angle(-3.0 * PI - 0.5) - (PI - 0.5)).abs() < 1e-5);
        for i in -2000..2000 {
            let a = i as f32 * 0.01 - 1e-7;
            let w = wrap_angle(a);
            assert!((-PI..=PI).contains(&w), "{w}");
            // Bit-identical to the reference's formula (no shortcut changes a result).
            assert_eq!(w, -PI + (a + PI).rem_euclid(2.0 * PI));
        }
    }

    #[test]
    fn angles_follow_the_reference_argument_order() {
        // Left of the heading is positive.
        use std::f64::consts::FRAC_PI_2;
        assert!((angle_between([1.0, 0.0], [0.0, 2.0]) - FRAC_PI_2).abs() < 1e-12);
        assert!((angle_between([0.0, 1.0], [1.0, 0.0]) + FRAC_PI_2).abs() < 1e-12);
        assert_eq!(angle_between([0.0, 0.0], [0.0, 0.0]), 0.0);
        // A zero vector has angle 0 in every quadrant (a plain dot product would give π for the
        // third one, where both products are −0).
        for ctr in [[-0.6, -0.8], [0.6, -0.8], [-0.6, 0.8], [0.6, 0.8]] {
            assert_eq!(angle_between(ctr, [0.0, 0.0]), 0.0);
        }
        for angles in [Angles::Reference, Angles::Invariant] {
            let r = relative(
                &Pose::new([0.0, 3.0], 0.5),
                &Pose::new([0.0, 0.0], FRAC_PI_2),
                angles,
            );
            assert!((r[0] - 3.0).abs() < 1e-6 && r[1].abs() < 1e-6);
            assert!((r[2] - (0.5 - PI / 2.0)).abs() < 1e-6);
        }
    }

    #[test]
    fn a_millimetre_offset_far_from_the_origin_keeps_its_direction() {
        // A parked agent's jitter, 300 m from the origin, in a frame rotated by 1.1 rad. In f32 the
        // positions carry ~3e-5 m of rounding, so the offset's direction would be off by ~1e-2 rad.
        let (s, c) = 1.1f64.sin_cos();
        let rot = |p: [f64; 2]| [c * p[0] - s * p[1], s * p[0] + c * p[1]];
        let (a, b) = (
            [300.123_456_7, -210.765_432_1],
            [300.124_056_7, -210.764_632_1],
        );
        let rel = |p: [f64; 2], q: [f64; 2], h: f64| {
            relative(&Pose::new(p, h), &Pose::new(q, h), Angles::Invariant)
        };
        let straight = rel(b, a, 0.2);
        let turned = rel(rot(b), rot(a), 1.3);
        assert!((straight[0] - 1e-3).abs() < 1e-9, "{straight:?}");
        assert!(
            (straight[1] - turned[1]).abs() < 1e-5,
            "{straight:?} {turned:?}"
        );
        let f32_offset = [
            (rot(b)[0] as f32 - rot(a)[0] as f32) as f64,
            (rot(b)[1] as f32 - rot(a)[1] as f32) as f64,
        ];
        let f32_angle = angle_between(heading_vector(1.3), f32_offset) as f32;
        assert!(
            (f32_angle - straight[1]).abs() > 1e-3,
            "the test must be sensitive"
        );
    }

    #[test]
    fn half_turns_land_on_one_side_in_every_frame() {
        // A crosswalk against its reversed twin (heading difference π) and a vertex behind another on
        // a straight line (offset angle π), in 100 rotated frames: under Invariant both land next to
        // −π every time; under Reference rounding sends some to +π.
        let (mut plus_reference, mut near_minus) = (0, 0);
        for i in 0..100 {
            let theta = i as f64 * 0.0631 - 3.1;
            let (s, c) = theta.sin_cos();
            let v = [c * 3.7 - s * 1.3, s * 3.7 + c * 1.3];
            let fwd = v[1].atan2(v[0]);
            let back = (-v[1]).atan2(-v[0]);
            let origin = [100.0 * c, -40.0 * s];
            let ahead = [origin[0] + 0.9 * v[0], origin[1] + 0.9 * v[1]];
            let twin = (Pose::new(origin, back), Pose::new(ahead, fwd));
            let line = (Pose::new(origin, fwd), Pose::new(ahead, fwd));
            for (src, dst, col) in [(twin.0, twin.1, 2), (line.0, line.1, 1)] {
                let r = relative(&src, &dst, Angles::Invariant);
                assert!((r[col] + PI).abs() < 1e-6, "θ = {theta}: {r:?}");
                near_minus += 1;
                if relative(&src, &dst, Angles::Reference)[col] > 0.0 {
                    plus_reference += 1;
                }
            }
        }
        assert_eq!(near_minus, 200);
        assert!(plus_reference > 0, "the test must be sensitive");
    }

    #[test]
    fn the_inlined_atan2_is_libms_to_a_few_ulps_and_keeps_its_half_turn_sides() {
        use std::f64::consts::PI;
        // A deterministic spread of directions and scales: every octant, near the axes, ratios
        // from 1e-12 to 1e12, and the reduction's thresholds (0.66, tan 3π/8).
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut cases = Vec::new();
        for _ in 0..200_000 {
            let angle = (next() * 2.0 - 1.0) * PI;
            let scale = 10f64.powf(next() * 8.0 - 4.0);
            cases.push((scale * angle.sin(), scale * angle.cos()));
        }
        for r in [
            1e-12,
            1e-6,
            0.5,
            0.66,
            0.660_000_1,
            1.0,
            2.414_213_562_373_095,
            3.0,
            1e6,
            1e12,
        ] {
            for (sy, sx) in [(1.0, 1.0), (-1.0, 1.0), (1.0, -1.0), (-1.0, -1.0)] {
                cases.push((sy * r, sx * 1.0));
                cases.push((sy * 1.0, sx * r));
            }
        }
        for &(y, x) in &cases {
            let (fast, libm) = (atan2(y, x), y.atan2(x));
            assert!(
                (fast - libm).abs() <= 4.0 * f64::EPSILON * libm.abs().max(1e-300),
                "atan2({y:e}, {x:e}): {fast:e} vs {libm:e}"
            );
        }
        // The half turns: on the side of y's sign, within rounding of ±π, the same after the cut.
        for y in [0.0, -0.0, 1e-300, -1e-300, 1e-17, -1e-17, 3e-16, -3e-16] {
            for x in [-1.0, -3.7, -1e-3, -250.0] {
                let (fast, libm) = (atan2(y, x), f64::atan2(y, x));
                assert_eq!(
                    fast.is_sign_negative(),
                    libm.is_sign_negative(),
                    "({y:e}, {x})"
                );
                assert!(
                    (fast - libm).abs() < 1e-15,
                    "({y:e}, {x}): {fast} vs {libm}"
                );
                let (fast, libm) = (off_the_cut(fast), off_the_cut(libm));
                assert!(
                    (fast - libm).abs() < 1e-15,
                    "({y:e}, {x}): {fast} vs {libm}"
                );
            }
        }
        // Zeros, axes and non-finite arguments as libm defines them.
        for (y, x) in [
            (0.0, 0.0),
            (-0.0, 0.0),
            (0.0, -0.0),
            (-0.0, -0.0),
            (1.0, 0.0),
            (-1.0, -0.0),
        ] {
            assert_eq!(
                atan2(y, x).to_bits(),
                f64::atan2(y, x).to_bits(),
                "({y}, {x})"
            );
        }
        assert!(atan2(f64::NAN, 1.0).is_nan());
        assert_eq!(atan2(f64::INFINITY, -1.0), f64::atan2(f64::INFINITY, -1.0));
    }

    #[test]
    fn the_cut_leaves_other_angles_alone() {
        use std::f64::consts::PI;
        for a in [0.0, 1.0, -3.0, -PI, PI - 2.0 * ANGLE_CUT] {
            assert_eq!(off_the_cut(a), a);
        }
        assert_eq!(off_the_cut(PI), -PI);
    }

    /// The vector pass gives `relative`'s bits on every edge: random poses at city scale, and the
    /// cases it hands back to `relative` or that sit on its selects' boundaries (a zero and a
    /// sub-micrometre offset, exact half turns, the octant boundaries of the reduced atan, heading
    /// differences near ±π and ±3π and past them, non-finite values), at every position in a chunk.
    #[test]
    fn the_vector_pass_gives_relatives_bits() {
        use rand::{Rng, SeedableRng};
        use std::f64::consts::{FRAC_PI_2, PI};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut edges: Vec<(Pose, Pose)> = (0..5000)
            .map(|_| {
                let centre = [rng.random_range(-5e3..5e3), rng.random_range(-5e3..5e3)];
                let at = |rng: &mut rand_chacha::ChaCha8Rng| {
                    [
                        centre[0] + rng.random_range(-60.0..60.0),
                        centre[1] + rng.random_range(-60.0..60.0),
                    ]
                };
                let (p, q) = (at(&mut rng), at(&mut rng));
                (
                    Pose::new(p, rng.random_range(-PI..PI)),
                    Pose::new(q, rng.random_range(-PI..PI)),
                )
            })
            .collect();
        let o = Pose::new([100.0, 200.0], 0.3);
        let at = |dx: f64, dy: f64, h: f64| Pose::new([100.0 + dx, 200.0 + dy], h);
        let dst_east = Pose::new([100.0, 200.0], 0.0);
        for (s, d) in [
            (o, o),
            (at(1e-7, 0.0, 0.3), o),
            (at(-2.0, 0.0, 0.0), dst_east),
            (at(-2.0, -0.0, PI), dst_east),
            (at(-2.0, 1e-300, 0.0), dst_east),
            (at(1.0, (3.0 * PI / 8.0).tan(), 0.0), dst_east),
            (at(1.0, 0.66, 0.0), dst_east),
            (at(0.0, 1.0, FRAC_PI_2), dst_east),
            (Pose::new([1.0, 2.0], PI), Pose::new([3.0, 4.0], -PI)),
            (Pose::new([1.0, 2.0], -PI), Pose::new([3.0, 4.0], PI)),
            (Pose::new([1.0, 2.0], 2.0 * PI), Pose::new([3.0, 4.0], -PI)),
            (Pose::new([1.0, 2.0], -2.0 * PI), Pose::new([3.0, 4.0], PI)),
            (Pose::new([1.0, 2.0], 9.0), Pose::new([3.0, 4.0], -9.0)),
            (Pose::new([1.0, 2.0], -9.0), Pose::new([3.0, 4.0], 9.0)),
            (Pose::new([1.0, 2.0], -4.0), Pose::new([3.0, 4.0], 3.0)),
            (Pose::new([1.0, 2.0], 4.0), Pose::new([3.0, 4.0], -3.0)),
            (Pose::new([f64::NAN, 2.0], 0.0), o),
            (Pose::new([f64::INFINITY, 2.0], 0.0), o),
            (Pose::new([1.0, 2.0], f64::NAN), o),
        ] {
            edges.push((s, d));
        }
        // Each special case at every lane of a chunk: shifted through eight positions.
        let specials = edges.len() - 5000;
        for shift in 1..LANES {
            let tail: Vec<_> = edges[edges.len() - specials..].to_vec();
            edges.extend(std::iter::repeat_n(edges[0], shift));
            edges.extend(tail);
        }
        for angles in [Angles::Invariant, Angles::Reference] {
            let ours = relatives(edges.len(), |i| edges[i], angles);
            assert_eq!(ours.len(), edges.len());
            for (i, ((s, d), r)) in edges.iter().zip(&ours).enumerate() {
                let want = relative(s, d, angles);
                let bits = |v: &[f32; 3]| v.map(f32::to_bits);
                assert_eq!(
                    bits(r),
                    bits(&want),
                    "edge {i} ({angles:?}): {r:?} vs {want:?}"
                );
            }
        }
    }
}
