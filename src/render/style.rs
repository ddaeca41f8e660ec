//! Colours, line widths and dash patterns: how each kind of thing looks. Public so that tests can look
//! for a colour in a picture.

use crate::scene::{AgentType, MarkType};

/// An sRGB colour with straight (not premultiplied) opacity in `0..=1`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Color {
    pub r: u8,
    pub g: u8,
    pub b: u8,
    pub a: f32,
}

impl Color {
    pub const fn rgb(r: u8, g: u8, b: u8) -> Self {
        Color { r, g, b, a: 1.0 }
    }

    /// The same colour at opacity `a` (clamped to `0..=1`).
    pub fn with_alpha(self, a: f32) -> Self {
        Color {
            a: a.clamp(0.0, 1.0),
            ..self
        }
    }

    /// `#rrggbb`, as SVG writes it (opacity goes into its own attribute).
    pub fn hex(self) -> String {
        format!("#{:02x}{:02x}{:02x}", self.r, self.g, self.b)
    }
}

/// Outside every drivable area.
pub const BACKGROUND: Color = Color::rgb(0x1b, 0x1e, 0x22);
/// Inside a drivable area (the rings of the road edges).
pub const DRIVABLE: Color = Color::rgb(0x34, 0x39, 0x3f);
pub const ROAD_EDGE: Color = Color::rgb(0x9a, 0xa0, 0xa6);
pub const CENTERLINE: Color = Color::rgb(0x5a, 0x6d, 0x82);
pub const CROSSWALK: Color = Color::rgb(0xe6, 0xe6, 0xe6);

pub const MARK_WHITE: Color = Color::rgb(0xf0, 0xf0, 0xf0);
pub const MARK_YELLOW: Color = Color::rgb(0xf5, 0xc5, 0x42);
pub const MARK_BLUE: Color = Color::rgb(0x4a, 0x90, 0xe2);
/// `NONE` (a lane border without paint) and `UNKNOWN` marks.
pub const MARK_UNPAINTED: Color = Color::rgb(0x70, 0x76, 0x7d);

/// The forecasts of the focal agent.
pub const FOCAL_FORECAST: Color = Color::rgb(0xff, 0x4f, 0xa3);
/// The forecasts of every other agent.
pub const FORECAST: Color = Color::rgb(0x37, 0xe0, 0xff);
/// What the agents really did (the scene's future).
pub const GROUND_TRUTH: Color = Color::rgb(0x5e, 0xe3, 0x5e);
/// Text and the scale bar.
pub const INK: Color = Color::rgb(0xf4, 0xf4, 0xf4);
/// Behind text, so that it stays readable over the map.
pub const PLATE: Color = Color {
    r: 0x10,
    g: 0x12,
    b: 0x14,
    a: 0.78,
};

/// Line widths in pixels (independent of the zoom, so thin things stay visible in whole-scene views).
pub const MARK_WIDTH: f32 = 2.0;
pub const DOUBLE_MARK_WIDTH: f32 = 1.4;
pub const ROAD_EDGE_WIDTH: f32 = 1.6;
pub const CENTERLINE_WIDTH: f32 = 1.0;
pub const HISTORY_WIDTH: f32 = 2.0;
pub const TRUTH_WIDTH: f32 = 2.0;
pub const MODE_WIDTH: f32 = 1.6;
pub const BEST_MODE_WIDTH: f32 = 3.0;
/// Radius of the dot at each mode's endpoint, and at the most likely one.
pub const MODE_END_RADIUS: f32 = 2.6;
pub const BEST_MODE_END_RADIUS: f32 = 4.5;

/// Painted dashes of dashed lane marks, in metres on and off.
pub const DASH_M: [f64; 2] = [3.0, 5.0];
/// Lines of a double mark are this far from the mark's polyline (metres; at least [`DOUBLE_GAP_PX`]).
pub const DOUBLE_OFFSET_M: f64 = 0.12;
pub const DOUBLE_GAP_PX: f64 = 1.4;

/// The opacity of a mode of probability `p` when the agent's most likely mode has `p_max`: the most
/// likely mode is opaque, a mode of probability 0 still faintly visible.
pub fn mode_opacity(p: f64, p_max: f64) -> f32 {
    if p_max.is_nan() || p_max <= 0.0 || !p.is_finite() {
        return 0.2;
    }
    (0.2 + 0.8 * (p / p_max).clamp(0.0, 1.0)) as f32
}

/// The fill of an agent's box.
pub fn agent_color(t: AgentType) -> Color {
    match t {
        AgentType::Vehicle => Color::rgb(0x5b, 0x7f, 0xd6),
        AgentType::Bus => Color::rgb(0x9a, 0x72, 0xf0),
        AgentType::Pedestrian => Color::rgb(0xf0, 0x9a, 0x48),
        AgentType::Motorcyclist | AgentType::Cyclist | AgentType::RiderlessBicycle => {
            Color::rgb(0x3f, 0xc1, 0xa5)
        }
        AgentType::Static
        | AgentType::Background
        | AgentType::Construction
        | AgentType::Unknown => Color::rgb(0x8a, 0x8f, 0x98),
    }
}

/// The footprint drawn for an agent type: length × width in metres, or `None` for a disc
/// (pedestrians).
pub fn agent_footprint(t: AgentType) -> Option<[f64; 2]> {
    match t {
        AgentType::Vehicle => Some([4.6, 2.0]),
        AgentType::Bus => Some([12.0, 2.6]),
        AgentType::Motorcyclist => Some([2.2, 0.9]),
        AgentType::Cyclist | AgentType::RiderlessBicycle => Some([1.9, 0.7]),
        AgentType::Pedestrian => None,
        AgentType::Static
        | AgentType::Background
        | AgentType::Construction
        | AgentType::Unknown => Some([1.2, 1.2]),
    }
}

/// One painted line of a lane mark.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Paint {
    Solid,
    Dashed,
    /// Not paint: a lane border drawn faintly and finely dotted.
    Dotted,
}

/// How a lane mark is drawn: its colour and its lines, left to right when looking along the polyline.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MarkStyle {
    pub color: Color,
    pub lines: MarkLines,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MarkLines {
    Single(Paint),
    /// (left line, right line).
    Double(Paint, Paint),
}

/// AV2 names mixed marks from the left line to the right one: `DASH_SOLID` is dashed on the left.
pub fn mark_style(m: MarkType) -> MarkStyle {
    use MarkLines::{Double, Single};
    use Paint::{Dashed, Dotted, Solid};
    let (color, lines) = match m {
        MarkType::DashSolidYellow => (MARK_YELLOW, Double(Dashed, Solid)),
        MarkType::DashSolidWhite => (MARK_WHITE, Double(Dashed, Solid)),
        MarkType::DashedWhite => (MARK_WHITE, Single(Dashed)),
        MarkType::DashedYellow => (MARK_YELLOW, Single(Dashed)),
        MarkType::DoubleSolidYellow => (MARK_YELLOW, Double(Solid, Solid)),
        MarkType::DoubleSolidWhite => (MARK_WHITE, Double(Solid, Solid)),
        MarkType::DoubleDashYellow => (MARK_YELLOW, Double(Dashed, Dashed)),
        MarkType::DoubleDashWhite => (MARK_WHITE, Double(Dashed, Dashed)),
        MarkType::SolidYellow => (MARK_YELLOW, Single(Solid)),
        MarkType::SolidWhite => (MARK_WHITE, Single(Solid)),
        MarkType::SolidDashWhite => (MARK_WHITE, Double(Solid, Dashed)),
        MarkType::SolidDashYellow => (MARK_YELLOW, Double(Solid, Dashed)),
        MarkType::SolidBlue => (MARK_BLUE, Single(Solid)),
        MarkType::None => (MARK_UNPAINTED, Single(Dotted)),
        MarkType::Unknown => (MARK_UNPAINTED, Single(Solid)),
    };
    MarkStyle { color, lines }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_mark_has_a_style_and_mixed_marks_differ_by_side() {
        for m in MarkType::ALL {
            let color = mark_style(*m).color;
            let name = m.as_str();
            if name.ends_with("WHITE") {
                assert_eq!(color, MARK_WHITE, "{name}");
            } else if name.ends_with("YELLOW") {
                assert_eq!(color, MARK_YELLOW, "{name}");
            }
        }
        assert_eq!(
            mark_style(MarkType::DashSolidWhite).lines,
            MarkLines::Double(Paint::Dashed, Paint::Solid)
        );
        assert_eq!(
            mark_style(MarkType::SolidDashYellow).lines,
            MarkLines::Double(Paint::Solid, Paint::Dashed)
        );
        assert_eq!(mark_style(MarkType::SolidYellow).color, MARK_YELLOW);
    }

    #[test]
    fn opacity_grows_with_probability() {
        assert_eq!(mode_opacity(0.5, 0.5), 1.0);
        assert!(mode_opacity(0.1, 0.5) < mode_opacity(0.3, 0.5));
        assert!(mode_opacity(0.0, 0.5) > 0.0);
        assert_eq!(mode_opacity(f64::NAN, 0.5), 0.2);
    }
}
