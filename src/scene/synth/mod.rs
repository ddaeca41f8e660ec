//! The synthetic driving world (in progress).

mod geom;
mod network;
mod signals;
mod traffic;

/// Knobs of the synthetic world.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthConfig {
    pub weight_four_way: f64,
    pub weight_three_way: f64,
    pub weight_road: f64,
    pub crosswalk_probability: f64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            weight_four_way: 0.45,
            weight_three_way: 0.35,
            weight_road: 0.2,
            crosswalk_probability: 0.8,
        }
    }
}
