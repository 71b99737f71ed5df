//! The command line: global flags, every `Config` option as a flag, the commands.

use std::path::PathBuf;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "ur2kid", version, about = "UR2KiD image matching and retrieval")]
pub struct Cli {
    /// Backbone weights file (default: $UR2KID_WEIGHTS, else weights/ur2kid-lite0.bpk).
    #[arg(long, global = true)]
    pub weights: Option<PathBuf>,
    /// Heads file from `ur2kid train` (default: the heads shipped for the backbone).
    #[arg(long, global = true)]
    pub heads: Option<PathBuf>,
    /// Backend: "cpu" (burn-flex, default), "ndarray", "wgpu" or "auto" (default: $UR2KID_BACKEND).
    #[arg(long, global = true)]
    pub backend: Option<String>,
    #[command(subcommand)]
    pub command: Command,
}

/// The options of `ur2kid::Config`, one flag each, all parsed by `Config::set`.
pub fn with_config_flags(mut command: clap::Command) -> clap::Command {
    for option in ur2kid::config::OPTIONS {
        // Built once per run, so leaking the few names is fine (clap keeps `&'static str`s).
        let flag: &'static str = Box::leak(ur2kid::config::kebab_case(option.name).into_boxed_str());
        command = command.arg(
            clap::Arg::new(option.name)
                .long(flag)
                .global(true)
                .allow_hyphen_values(true)
                .value_name("VALUE")
                .help(option.cli_help())
                .help_heading("Options"),
        );
    }
    command
}

pub fn config_pairs(matches: &clap::ArgMatches) -> Vec<(&'static str, serde_json::Value)> {
    ur2kid::config::OPTIONS
        .iter()
        .filter_map(|o| matches.get_one::<String>(o.name).map(|v| (o.name, ur2kid::config::parse_value(v))))
        .collect()
}

#[derive(Subcommand)]
pub enum Command {
    /// Keypoints, descriptors and the global descriptor of photos, as JSON.
    Extract {
        /// IMG OUT.json, or with --out-dir any number of photos.
        #[arg(required = true)]
        paths: Vec<PathBuf>,
        /// Write DIR/<photo name>.json for each photo.
        #[arg(long)]
        out_dir: Option<PathBuf>,
    },
    /// Match two photos: matches, inliers, model, retrieval score, timings.
    Match {
        /// A photo, or the JSON `extract` wrote of one.
        a: PathBuf,
        b: PathBuf,
        #[arg(long)]
        json: Option<PathBuf>,
        /// Draw both photos side by side with the inlier matches.
        #[arg(long)]
        viz: Option<PathBuf>,
        /// Draw photo A, photo B warped onto it by the verified homography, and the two blended
        /// (needs `--model homography`).
        #[arg(long)]
        warp: Option<PathBuf>,
    },
    /// Index folders of photos for `search` (recursive; re-running adds only new or changed files).
    Index {
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        /// Bits a descriptor component is kept in: 8, 4, 2 or 1 (its sign); a new index only.
        #[arg(long)]
        descriptor_bits: Option<u8>,
        /// The strongest keypoints of each photo kept for re-ranking; a new index only.
        #[arg(long)]
        keypoints_kept: Option<usize>,
    },
    /// Write an index as the file a web page opens over HTTP (`Index.open(url)`): the global
    /// descriptors first, then each photo's record, read by range requests.
    Export {
        index: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Search an index with a photo: global descriptor, then the best hits re-ranked by
    /// verified local matches.
    Search {
        index: PathBuf,
        query: PathBuf,
        #[arg(long, default_value_t = ur2kid::retrieval::DEFAULT_TOP)]
        top: usize,
        /// Hits re-ranked by verified inliers (0: global descriptor only).
        #[arg(long, default_value_t = ur2kid::retrieval::DEFAULT_RERANK)]
        rerank: usize,
        /// Write {"results": [{"path", "score", "inliers", "reranked"}, ...]}, best first.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Top-5 ImageNet classes of a photo (checks the converted weights).
    Classify { image: PathBuf },
    /// Train the student descriptor and the FPN global head on a photo collection
    /// (`places/<place>/*.jpg`, optionally `sf-streets/` with `gps.tsv`) and write a heads file.
    Train(Box<ur2kid::train::TrainConfig>),
    /// Calibrate the same-place verdict of a heads file (--heads, default the shipped ones)
    /// again on the photos it held out, and write the file with the new rules.
    Calibrate {
        #[arg(long, default_value = ur2kid::train::DEFAULT_DATA)]
        data: PathBuf,
        #[arg(long, default_value = ur2kid::train::DEFAULT_HEADS)]
        out: PathBuf,
        /// Where the pairs' scores and inliers are written (verdict-pairs.csv).
        #[arg(long, default_value = ur2kid::train::DEFAULT_LOG_DIR)]
        log_dir: PathBuf,
        /// Pairs per label (same place, other place).
        #[arg(long, default_value_t = 300)]
        pairs: usize,
        /// Fit the global descriptor's whitening anew first, with this β (0..=1; the default
        /// of training is 0.25), on the heads' training photos.
        #[arg(long)]
        whiten: Option<f64>,
    },
    /// Convert an efficientnet-liteN PyTorch checkpoint into weights/ files.
    Convert {
        checkpoint: PathBuf,
        #[arg(long, default_value = "lite0")]
        variant: String,
        #[arg(long, default_value = "weights")]
        out_dir: PathBuf,
    },
}
