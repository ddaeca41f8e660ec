//! The geometry helpers of QCNET_SPEC §2.1, in f32 as the model consumes them. Every relative feature of
//! every edge set is built from these, so the conventions (wrap range, atan2 argument order) live here
//! once.

use std::f32::consts::PI;

/// Wraps an angle to [−π, π) with a floor modulo, as the reference's `wrap_angle` (torch `%`).
pub fn wrap_angle(angle: f32) -> f32 {
    let wrapped = -PI + (angle + PI).rem_euclid(2.0 * PI);
    // rem_euclid can round up to exactly 2π for inputs a hair below a multiple of 2π; fold that
    // back so the result really stays in [−π, π).
    if wrapped >= PI {
        wrapped - 2.0 * PI
    } else {
        wrapped
    }
}

/// Signed angle from vector `ctr` to vector `nbr`: atan2(cross, dot). Zero vectors give 0 (atan2(0, 0)),
/// never NaN.
pub fn angle_between(ctr: [f32; 2], nbr: [f32; 2]) -> f32 {
    let cross = ctr[0] * nbr[1] - ctr[1] * nbr[0];
    let dot = ctr[0] * nbr[0] + ctr[1] * nbr[1];
    cross.atan2(dot)
}

/// The unit vector of a heading.
pub fn heading_vector(heading: f32) -> [f32; 2] {
    let (sin, cos) = heading.sin_cos();
    [cos, sin]
}

/// The 3 relative features shared by every spatial edge set, for a message from `src` to `dst`:
/// [|p_src − p_dst|, angle of (p_src − p_dst) in the destination's heading frame,
/// wrap(ψ_src − ψ_dst)].
pub fn relative(src_pos: [f32; 2], src_heading: f32, dst_pos: [f32; 2], dst_heading: f32) -> [f32; 3] {
    let d = [src_pos[0] - dst_pos[0], src_pos[1] - dst_pos[1]];
    [
        d[0].hypot(d[1]),
        angle_between(heading_vector(dst_heading), d),
        wrap_angle(src_heading - dst_heading),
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
        for i in -2000..2000 {
            let w = wrap_angle(i as f32 * 0.01 - 1e-7);
            assert!((-PI..PI).contains(&w), "{w}");
        }
    }

    #[test]
    fn angles_follow_the_reference_argument_order() {
        // Left of the heading is positive.
        assert!((angle_between([1.0, 0.0], [0.0, 2.0]) - PI / 2.0).abs() < 1e-6);
        assert!((angle_between([0.0, 1.0], [1.0, 0.0]) + PI / 2.0).abs() < 1e-6);
        assert_eq!(angle_between([0.0, 0.0], [0.0, 0.0]), 0.0);
        let r = relative([0.0, 3.0], 0.5, [0.0, 0.0], PI / 2.0);
        assert!((r[0] - 3.0).abs() < 1e-6 && r[1].abs() < 1e-6);
        assert!((r[2] - (0.5 - PI / 2.0)).abs() < 1e-6);
    }
}
