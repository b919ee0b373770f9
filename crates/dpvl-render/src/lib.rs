//! Synthetic training data for dpvl (paper Sec. 4.1, following PVNet: rendered images and
//! "cut and paste" composites): a software rasteriser, pose sampling over the view sphere,
//! backgrounds, and composition with distractors. Plain Rust, no GPU, no Blender.

pub mod background;
pub mod compose;
pub mod dataset;
pub mod outline;
pub mod poses;
pub mod raster;

pub use raster::{render, silhouette, Frame, Light, RenderInstance, Silhouette};
