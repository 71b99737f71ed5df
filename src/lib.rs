//! UR2KiD: keypoints, local descriptors and a global descriptor from one network, for image
//! matching and retrieval, natively and in the browser.

pub mod backend;
pub mod classify;
pub mod config;
pub mod error;
pub mod features;
#[cfg(test)]
mod generated;
pub mod geometry;
pub mod heads;
pub mod image;
pub mod matching;
pub mod metrics;
pub mod model;
pub mod output;
pub mod pipeline;
pub mod profile;
mod readback;
pub mod retrieval;
pub mod rng;
pub mod timing;
pub mod track;
#[cfg(feature = "native")]
pub mod train;
pub mod types;
pub mod views;
pub mod viz;
#[cfg(target_arch = "wasm32")]
pub mod web;
pub mod weights;

pub use backend::{Backend, BackendChoice};
pub use config::Config;
pub use error::{Error, Result};
pub use pipeline::Ur2kid;
pub use types::{Features, MatchResult, SparseFeatures};
