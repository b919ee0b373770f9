//! The learned part of dpvl, on tch (libtorch): PVNet's network (ResNet18 at output stride 8
//! with a skip decoder), its losses with the paper's differentiable proxy voting loss (DPVL,
//! Sec. 3.2), Adam with PVNet's schedule, training, and self-contained checkpoints.

pub mod adam;
pub mod checkpoint;
pub mod gradnorm;
pub mod loss;
pub mod network;
pub mod precision;
pub mod samples;
pub mod train;
pub mod weights;

pub use network::PvNet;
