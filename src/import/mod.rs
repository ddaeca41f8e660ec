//! Importing weights trained elsewhere into model folders (`lanet import`): a reader of PyTorch
//! checkpoints, the QCNet hyper-parameter mapping, and the provenance record written beside the
//! weights.

pub mod provenance;
pub mod qcnet;
pub mod torch;
