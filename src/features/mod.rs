//! Local and global features from backbone stage outputs.

pub mod detect;
pub mod global;
pub mod local;
pub mod refine;

pub use detect::{Detection, DetectorConfig, GridKeypoint};
