//! `ur2kid train`'s options and where it reads and writes by default.

use super::*;

/// Where `ur2kid train` and `ur2kid calibrate` read and write by default.
pub const DEFAULT_DATA: &str = "../shared/data/train";
pub const DEFAULT_HEADS: &str = "heads/ur2kid-lite0-heads.bpk";
pub const DEFAULT_LOG_DIR: &str = "docs/training";

/// `ur2kid train`'s options.
#[derive(clap::Args, Clone, Debug, Serialize, Deserialize)]
pub struct TrainConfig {
    /// The collection: places/<place>/*.jpg and optionally sf-streets/*.jpg with gps.tsv.
    #[arg(long, default_value = DEFAULT_DATA)]
    pub data: PathBuf,
    /// The heads file to write.
    #[arg(long, default_value = DEFAULT_HEADS)]
    pub out: PathBuf,
    /// Cached features, verified pairs and checkpoints (default: $HOME/.cache/ur2kid/train).
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Loss curves and validation figures (CSV and PNG).
    #[arg(long, default_value = DEFAULT_LOG_DIR)]
    pub log_dir: PathBuf,
    #[arg(long, default_value_t = 10)]
    pub epochs: usize,
    /// Tuples per epoch (queries drawn afresh each epoch).
    #[arg(long, default_value_t = 400)]
    pub queries: usize,
    /// Tuples per batch.
    #[arg(long, default_value_t = 5)]
    pub batch: usize,
    /// Negatives per tuple.
    #[arg(long, default_value_t = 5)]
    pub negatives: usize,
    /// Photos a query's negatives are mined from, drawn afresh each epoch.
    #[arg(long, default_value_t = 500)]
    pub pool: usize,
    /// Student dimensions per teacher block (stage 3, stage 5).
    #[arg(long, value_delimiter = ',', default_value = "16,112")]
    pub student_dims: Vec<usize>,
    /// Channels of each pyramid level (the global descriptor has 4x as many).
    #[arg(long, default_value_t = 64)]
    pub fpn_dim: usize,
    /// Average-pool the pyramid's stages over this many cells a side first (cost / pool²).
    #[arg(long, default_value_t = 2)]
    pub fpn_pool: usize,
    /// Adam's learning rate, decayed by exp(-0.1 epoch).
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    /// Margin of the matching loss between the positive's and each negative's similarity.
    #[arg(long, default_value_t = 0.1)]
    pub margin: f32,
    /// Margin of the contrastive loss on global descriptors (the paper's 0.85).
    #[arg(long, default_value_t = 0.85)]
    pub contrastive_margin: f32,
    /// Weight of the distillation loss (the paper's 0.1).
    #[arg(long, default_value_t = 0.1)]
    pub distill_weight: f32,
    /// Dropout2d rate on the teacher features before the student.
    #[arg(long, default_value_t = 0.1)]
    pub dropout: f32,
    /// Adam's L2 weight decay.
    #[arg(long, default_value_t = 0.0)]
    pub weight_decay: f32,
    /// Start the pyramid's convolutions from the training photos' principal components
    /// (`pca`: each level's centre tap projects onto its stage's top components, both signs)
    /// or at random (`random`).
    #[arg(long, default_value = "pca")]
    pub fpn_init: String,
    /// Start the student from each teacher block's principal directions (`pca`: the
    /// projection that keeps the most of the teacher's inner products) or at random (`random`).
    #[arg(long, default_value = "pca")]
    pub student_init: String,
    /// Whitening of the principal start: direction k is scaled by `(λ_k / λ_1)^(-β/2)`, so
    /// 0 keeps the teacher's inner products and 1 whitens fully (each direction weighs alike).
    #[arg(long, default_value_t = 0.0)]
    pub student_whiten: f64,
    /// Weight of block B2 against B3 in the teacher's and the student's descriptors: the
    /// extraction option `--b2-weight`, which the CLI copies here.
    #[arg(skip = Config::default().b2_weight)]
    #[serde(default = "default_b2_weight")]
    pub b2_weight: f32,
    /// Longer side at which the teacher's keypoints and descriptors are extracted.
    #[arg(long, default_value_t = 640)]
    pub local_size: u32,
    /// Teacher keypoints cached per photo (the strongest).
    #[arg(long, default_value_t = 1024)]
    pub keypoints: usize,
    /// Longer side at which the pyramid's input is cached.
    #[arg(long, default_value_t = 512)]
    pub global_size: u32,
    /// Positive candidates verified per photo (the most similar by untrained GeM).
    #[arg(long, default_value_t = 5)]
    pub candidates: usize,
    /// RANSAC inliers a positive needs.
    #[arg(long, default_value_t = 30)]
    pub min_inliers: usize,
    /// Places held out for validation (default: drawn with the seed).
    #[arg(long, value_delimiter = ',')]
    pub val_places: Vec<String>,
    /// Share of the place photos (if no places are named) and of the GPS photos held out.
    #[arg(long, default_value_t = 0.2)]
    pub val_share: f64,
    /// Held-out place photos matched against a warped copy of themselves each epoch (MMA of
    /// the student against the teacher).
    #[arg(long, default_value_t = 60)]
    pub warp_photos: usize,
    /// Validation pairs per label (same place, other place) for the verdict's calibration.
    #[arg(long, default_value_t = 300)]
    pub verdict_pairs: usize,
    /// β of the global descriptor's whitening, fitted on training photos once the heads are
    /// trained (0: the PCA rotation alone, 1: full whitening); skipped with fewer photos than
    /// dimensions.
    #[arg(long, default_value_t = DEFAULT_WHITEN)]
    #[serde(default = "default_whiten")]
    pub whiten: f64,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Continue from the last checkpoint in the cache folder.
    #[arg(long)]
    pub resume: bool,
}

/// The whitening's β: the best measured (docs/benchmarks.md, "Whitening the global descriptor").
pub const DEFAULT_WHITEN: f64 = 0.25;

fn default_whiten() -> f64 {
    DEFAULT_WHITEN
}

pub(super) fn default_b2_weight() -> f32 {
    Config::default().b2_weight
}

impl TrainConfig {
    pub(super) fn block_weights(&self) -> [f32; 2] {
        Config { b2_weight: self.b2_weight, ..Config::default() }.block_weights()
    }
}
