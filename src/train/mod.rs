//! Training the heads without point correspondences (the paper's second half): from
//! image-level tuples (query, verified positive, hard negatives), the student descriptor with
//! the matching loss and the cross-dimension distillation, and the FPN global head with the
//! contrastive loss, `L = LM(student) + LC + 0.1 LDis`, the backbone frozen (so its own
//! matching losses, `LM(B2) + LM(B3)`, are constants and left out).
//!
//! `ur2kid train` runs [`run`]: scan and split the collection, cache the frozen backbone's
//! features, verify positives, then epochs of mining and Adam steps with validation, and at the
//! end the calibration of the same-place verdict and the heads file.

pub mod cache;
mod calibration;
mod config;
pub mod data;
mod init;
pub mod loss;
mod plot;
mod report;
mod run;
mod trainer;
pub mod tuples;
mod validation;
pub mod warp;

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::{Module, Param};
use burn::optim::decay::WeightDecayConfig;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use self::cache::{CacheSettings, Cached};
use self::data::Photo;
use self::tuples::{Positive, Tuple};
use crate::config::Config;
use crate::error::{Error, Result};
use crate::heads::GlobalHead;
use crate::heads::{Fpn, Heads, HeadsConfig, HeadsInfo, SamePlaceRule, Student, ValidationSplit};
use crate::metrics::{RetrievalScores, balanced_accuracy, rank_each_against_the_rest};
use crate::pipeline::Ur2kid;
use crate::rng::Rng;

pub use calibration::*;
pub use config::*;
use init::*;
use report::*;
pub use run::run;
pub use trainer::*;
pub use validation::*;
