//! The categorical vocabularies of a scene, with the spellings AV2 uses in its files.

use serde::{Deserialize, Serialize};

/// Defines a fieldless enum with its AV2 spelling, a dense index (the model's embedding row) and parsing.
macro_rules! vocabulary {
    ($(#[$meta:meta])* $name:ident { $($variant:ident => $text:literal),+ $(,)? }) => {
        $(#[$meta])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
        pub enum $name { $($variant),+ }

        impl $name {
            /// Every value, in index order.
            pub const ALL: &'static [$name] = &[$($name::$variant),+];

            /// The spelling used in AV2 files.
            pub fn as_str(self) -> &'static str {
                match self { $($name::$variant => $text),+ }
            }

            /// Dense index in `0..ALL.len()`.
            pub fn index(self) -> usize {
                self as usize
            }

            /// Parses the AV2 spelling (exact match).
            pub fn parse(text: &str) -> Option<Self> {
                match text { $($text => Some($name::$variant),)+ _ => None }
            }
        }

        // Serialized with the AV2 spelling, so the serde types of AV2 files use these enums directly.
        impl Serialize for $name {
            fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
                serializer.serialize_str(self.as_str())
            }
        }

        impl<'de> Deserialize<'de> for $name {
            fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
                let text = <std::borrow::Cow<'de, str>>::deserialize(deserializer)?;
                Self::parse(&text).ok_or_else(|| {
                    serde::de::Error::custom(format!(
                        "unknown {} {:?}", stringify!($name), text
                    ))
                })
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.as_str())
            }
        }
    };
}

vocabulary! {
    /// The 10 AV2 object types, in the order QCNet embeds them.
    AgentType {
        Vehicle => "vehicle",
        Pedestrian => "pedestrian",
        Motorcyclist => "motorcyclist",
        Cyclist => "cyclist",
        Bus => "bus",
        Static => "static",
        Background => "background",
        Construction => "construction",
        RiderlessBicycle => "riderless_bicycle",
        Unknown => "unknown",
    }
}

vocabulary! {
    /// AV2 `object_category`; the index is the integer stored in the parquet files.
    AgentCategory {
        Fragment => "fragment",
        Unscored => "unscored",
        Scored => "scored",
        Focal => "focal",
    }
}

impl AgentCategory {
    /// From AV2's integer code (0 fragment … 3 focal).
    pub fn from_code(code: i64) -> Option<Self> {
        usize::try_from(code)
            .ok()
            .and_then(|i| Self::ALL.get(i).copied())
    }
}

vocabulary! {
    /// AV2 `lane_type`.
    LaneType {
        Vehicle => "VEHICLE",
        Bike => "BIKE",
        Bus => "BUS",
    }
}

vocabulary! {
    /// The 15 AV2 lane-mark types, in the order of QCNet's point-type vocabulary.
    MarkType {
        DashSolidYellow => "DASH_SOLID_YELLOW",
        DashSolidWhite => "DASH_SOLID_WHITE",
        DashedWhite => "DASHED_WHITE",
        DashedYellow => "DASHED_YELLOW",
        DoubleSolidYellow => "DOUBLE_SOLID_YELLOW",
        DoubleSolidWhite => "DOUBLE_SOLID_WHITE",
        DoubleDashYellow => "DOUBLE_DASH_YELLOW",
        DoubleDashWhite => "DOUBLE_DASH_WHITE",
        SolidYellow => "SOLID_YELLOW",
        SolidWhite => "SOLID_WHITE",
        SolidDashWhite => "SOLID_DASH_WHITE",
        SolidDashYellow => "SOLID_DASH_YELLOW",
        SolidBlue => "SOLID_BLUE",
        None => "NONE",
        Unknown => "UNKNOWN",
    }
}

impl MarkType {
    /// Whether a vehicle may cross this mark from the lane that has it as its `side` boundary.
    /// `NONE` (no paint) and dashed marks are crossable; solid, double-solid, blue and `UNKNOWN` are
    /// not; mixed marks only from their dashed side.
    pub fn crossable_from(self, side: Side) -> bool {
        use MarkType::*;
        match self {
            DashedWhite | DashedYellow | DoubleDashWhite | DoubleDashYellow | None => true,
            // AV2 names mixed marks from the left line to the right line: DASH_SOLID has the dashed
            // line on the left. A lane to the right of the mark (mark is its left boundary) touches the
            // solid line; a lane to the left (mark is its right boundary) touches the dashed line.
            DashSolidWhite | DashSolidYellow => side == Side::Right,
            SolidDashWhite | SolidDashYellow => side == Side::Left,
            SolidWhite | SolidYellow | DoubleSolidWhite | DoubleSolidYellow | SolidBlue
            | Unknown => false,
        }
    }
}

/// Which side of a lane a boundary lies on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Side {
    Left,
    Right,
}

vocabulary! {
    /// Typed relations between map elements (MODEL.md §10), read as "`from` is the … of `to`".
    RelationKind {
        Predecessor => "predecessor",
        Successor => "successor",
        LeftNeighbour => "left_neighbour",
        RightNeighbour => "right_neighbour",
        LeftBoundaryOf => "left_boundary_of",
        RightBoundaryOf => "right_boundary_of",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vocabularies_round_trip_their_spelling() {
        for t in AgentType::ALL {
            assert_eq!(AgentType::parse(t.as_str()), Some(*t));
        }
        for m in MarkType::ALL {
            assert_eq!(MarkType::parse(m.as_str()), Some(*m));
        }
        assert_eq!(AgentType::ALL.len(), 10);
        assert_eq!(MarkType::ALL.len(), 15);
        assert_eq!(AgentCategory::from_code(3), Some(AgentCategory::Focal));
        assert_eq!(AgentCategory::from_code(4), None);
        assert_eq!(AgentCategory::from_code(-1), None);
        assert_eq!(AgentType::parse("car"), None);
    }

    #[test]
    fn mixed_marks_are_crossable_from_the_dashed_side_only() {
        // The lane to the left of a DASH_SOLID mark has it as its right boundary and sees the dash.
        assert!(MarkType::DashSolidYellow.crossable_from(Side::Right));
        assert!(!MarkType::DashSolidYellow.crossable_from(Side::Left));
        assert!(MarkType::SolidDashWhite.crossable_from(Side::Left));
        assert!(!MarkType::DoubleSolidYellow.crossable_from(Side::Left));
        assert!(MarkType::DashedWhite.crossable_from(Side::Left));
    }
}
