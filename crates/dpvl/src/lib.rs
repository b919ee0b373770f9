//! dpvl: 6DoF object pose estimation from one RGB image with the differentiable proxy voting
//! loss (Yu et al., "6DoF Object Pose Estimation via Differentiable Proxy Voting Loss").
//!
//! This crate is the top of the pipeline: evaluation in the paper's terms, benchmarks, the
//! embedded default object, and the `dpvl` command line. The maths lives in `dpvl-geometry`
//! and the file formats in `dpvl-data`; nothing here is needed by them.

pub mod assets;
pub mod bench;
pub mod cli;
pub mod demo;
pub mod eval;
pub mod eval_cmd;
pub mod experiment;
pub mod overlay;
pub mod plot;
pub mod predict;
pub mod predict_cmd;
pub mod synth;
pub mod train_cmd;
