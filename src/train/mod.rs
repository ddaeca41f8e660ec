//! Training (`lanet train`): QCNet's objective plus CAIP's sparsity term (`model::loss`), AdamW with the
//! reference's weight-decay split, warm-up + cosine schedule and gradient clipping ([`optim`]), data
//! from the synthetic world or an AV2 split built by a background thread ([`data`]), resumable
//! checkpoints ([`trainer`]) and the run folder ([`run`]).
//!
//! Reproducibility: the initialisation is seeded, the batch of each step is a function of the step,
//! and the optimiser visits parameters in name order, so a run with `dropout = 0` is bit-for-bit
//! repeatable and a resumed run continues exactly. With dropout > 0 it is not: candle's CPU dropout
//! draws from the thread RNG, which cannot be seeded.

pub mod data;
pub mod optim;
pub mod run;
pub mod trainer;

pub use data::DataSource;
pub use optim::OptimConfig;
pub use trainer::{StepStats, TrainConfig, Trainer};
