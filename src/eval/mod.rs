//! Evaluation: the AV2 metric definitions and the baselines they are compared against.

pub mod baselines;
pub mod evaluate;
pub mod metrics;
pub mod submission;

pub use metrics::{agent_metrics, Accumulator, AgentMetrics, Summary, Truth};
