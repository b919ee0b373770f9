//! dpvl: 6DoF object pose estimation from one RGB image with the differentiable proxy voting
//! loss (Yu et al., "6DoF Object Pose Estimation via Differentiable Proxy Voting Loss").
//!
//! This crate is the top of the pipeline: the [`Estimator`] to embed in a program, evaluation
//! in the paper's terms, benchmarks, the embedded default object, and the `dpvl` command line.
//! The maths lives in `dpvl-geometry` and the file formats in `dpvl-data`; nothing here is
//! needed by them.

pub mod assets;
pub mod bench;
pub mod commands;
pub mod estimator;
pub mod eval;
pub mod evaluate;
pub mod interrupt;
pub mod journal;
pub mod overlay;
pub mod plot;
pub mod predict;
pub mod silhouette_depth;
pub mod synth;

pub use dpvl_data::Mesh;
pub use dpvl_geometry::{Camera, Pose};
pub use estimator::{Estimate, Estimator, EstimatorOptions};
pub use image;
pub use predict::PnpMode;
pub use tch::Device;
