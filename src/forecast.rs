//! The forecast of one agent, as every part of the crate speaks it: the model's readout
//! ([`crate::model::ModelOutput::forecasts`]), the baselines, the metrics, submission files and
//! pictures. Serving converts it to its protobuf message only at the gRPC edge.

/// One agent's forecast: its K modes (most probable first where the model's per-scene readout made
/// it, in the source's order otherwise).
#[derive(Clone, Debug, PartialEq)]
pub struct Forecast {
    pub agent_id: String,
    pub modes: Vec<Mode>,
}

/// One mode: a trajectory of future positions in the global frame and its probability.
#[derive(Clone, Debug, PartialEq)]
pub struct Mode {
    pub probability: f64,
    /// Position per future step.
    pub positions: Vec<[f64; 2]>,
    /// Heading per future step, wrapped to [−π, π), when the source predicts headings.
    pub headings: Option<Vec<f64>>,
    /// Laplace scales of the positions per future step, along the agent's own axes at the current
    /// step (`[forward, left]`), when the source predicts them.
    pub scales: Option<Vec<[f64; 2]>>,
}

impl Mode {
    /// A mode of positions only (baselines, submission files, pictures).
    pub fn new(probability: f64, positions: Vec<[f64; 2]>) -> Self {
        Mode {
            probability,
            positions,
            headings: None,
            scales: None,
        }
    }
}

impl Forecast {
    /// The modes' probabilities, in mode order.
    pub fn probabilities(&self) -> impl Iterator<Item = f64> + '_ {
        self.modes.iter().map(|m| m.probability)
    }
}
