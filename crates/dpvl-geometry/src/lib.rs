//! Geometry for dpvl: cameras, rigid poses, object keypoints, RANSAC keypoint voting,
//! EPnP with refinement, and the pose metrics of the paper's tables.
//!
//! Everything here is plain `f64`/`f32` maths on plain data, with no I/O, so that it can be
//! tested and benchmarked without a dataset or a network.

pub mod camera;
pub mod crop;
pub mod keypoints;
pub mod metrics;
pub mod pnp;
pub mod pose;
pub mod voting;

pub use camera::Camera;
pub use crop::{Crop, CropRule};
pub use keypoints::{farthest_point_sampling, object_keypoints, Keypoints2d, Keypoints3d};
pub use metrics::{add, add_s, cm_degree, projection_2d, ModelPoints};
pub use pnp::{epnp, refine_pose, solve_pnp, PnpError};
pub use pose::Pose;
pub use voting::{vote_keypoints, VoteConfig, VotedKeypoint};
