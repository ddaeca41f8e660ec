//! The geometry helpers of QCNET_SPEC §2.1, in f32 as the model consumes them. Every relative feature of
//! every edge set is built from these, so the conventions (wrap range, atan2 argument order) live here
//! once.

use std::f32::consts::PI;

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

/// Signed angle from vector `ctr` to vector `nbr`: atan2(cross, dot), never NaN. The dot product is
/// summed from +0.0, as torch's reduction in the reference does: for a zero `nbr` both products can be
/// −0, and a plain sum would give dot = −0 and an angle of ±π; from +0.0 it is +0 and the angle 0.
pub fn angle_between(ctr: [f32; 2], nbr: [f32; 2]) -> f32 {
    let cross = ctr[0] * nbr[1] - ctr[1] * nbr[0];
    let dot = 0.0 + ctr[0] * nbr[0] + ctr[1] * nbr[1];
    cross.atan2(dot)
}

/// The unit vector of a heading.
pub fn heading_vector(heading: f32) -> [f32; 2] {
    let (sin, cos) = heading.sin_cos();
    [cos, sin]
}

/// A node's position and heading, with the heading's unit vector computed once (every edge into the
/// node needs it).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub pos: [f32; 2],
    pub heading: f32,
    pub dir: [f32; 2],
}

impl Pose {
    pub fn new(pos: [f32; 2], heading: f32) -> Pose {
        Pose {
            pos,
            heading,
            dir: heading_vector(heading),
        }
    }
}

/// The 3 relative features shared by every spatial edge set, for a message from `src` to `dst`:
/// [|p_src − p_dst|, angle of (p_src − p_dst) in the destination's heading frame,
/// wrap(ψ_src − ψ_dst)].
pub fn relative(src: &Pose, dst: &Pose) -> [f32; 3] {
    let d = [src.pos[0] - dst.pos[0], src.pos[1] - dst.pos[1]];
    [
        (d[0] * d[0] + d[1] * d[1]).sqrt(),
        angle_between(dst.dir, d),
        wrap_angle(src.heading - dst.heading),
    ]
}

/// Squared 2-D distance in f32 (the radius tests compare it with r², like the reference).
pub fn dist2(a: [f32; 2], b: [f32; 2]) -> f32 {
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
        assert!((angle_between([1.0, 0.0], [0.0, 2.0]) - PI / 2.0).abs() < 1e-6);
        assert!((angle_between([0.0, 1.0], [1.0, 0.0]) + PI / 2.0).abs() < 1e-6);
        assert_eq!(angle_between([0.0, 0.0], [0.0, 0.0]), 0.0);
        // A zero vector has angle 0 in every quadrant (a plain dot product would give π for the
        // third one, where both products are −0).
        for ctr in [[-0.6, -0.8], [0.6, -0.8], [-0.6, 0.8], [0.6, 0.8]] {
            assert_eq!(angle_between(ctr, [0.0, 0.0]), 0.0);
        }
        let r = relative(
            &Pose::new([0.0, 3.0], 0.5),
            &Pose::new([0.0, 0.0], PI / 2.0),
        );
        assert!((r[0] - 3.0).abs() < 1e-6 && r[1].abs() < 1e-6);
        assert!((r[2] - (0.5 - PI / 2.0)).abs() < 1e-6);
    }
}
