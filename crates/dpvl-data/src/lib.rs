//! Data for dpvl: CAD models (PLY), BOP datasets (the format every dataset we read or write
//! uses, real or synthetic), and BOP-challenge results files.
//!
//! Every reader returns a [`DataError`] that names the file and the problem; nothing here
//! panics on bad input.

pub mod augment;
pub mod bop;
pub mod bop_writer;
pub mod error;
pub mod ply;
pub mod results;
pub mod testdata;

pub use bop::{BopDataset, GtInfo, GtInstance, ModelInfo, ModelsInfo, Scene, SceneImage};
pub use error::DataError;
pub use ply::Mesh;
pub use results::BopResult;
