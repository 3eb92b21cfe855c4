//! `calvin-tool windows DATASET --out OUT [--features tcp,rel_action6,scene_diff]
//!  [--labeled-len 64] [--unlabeled-len 1024 --stride 1024] [--keep-tail] [--splits ...]
//!  [--scene-diff backward|forward] [--normalize stats.json] [--block-order colour|raw]`
//!
//! Training-ready tensors, readable with numpy alone (docs/windows.md). Per split and kind
//! (`labeled`, `unlabeled`): `OUT/windows/<split>/<kind>.npy` float32 `[N, T, F]` (C order,
//! memory-mappable), `labeled_labels.npy` int64 task ids, `<kind>_index.parquet` (one row per
//! window) and `<kind>_index.npy` (its numbers, for numpy alone); `frames.npy` and
//! `frames_index.npy`: every frame of the split, for readers that cut windows of their own
//! (`calvin_tool.data.Frames`, docs/training.md). `OUT/windows/features.json` lists the features
//! in tensor order. DATASET is a CALVIN root, our Parquet output or our MCAP: the same bytes
//! from each. This module parses the flags; `crate::pipeline::windows` cuts and writes.

use std::path::PathBuf;
use std::process::ExitCode;

use crate::error::Result;
use crate::model::BlockOrder;
use crate::pipeline::shard;
use crate::pipeline::windows::{self, Request};
use crate::schema::DiffDirection;
use crate::source::ReadOptions;
use crate::source::DEFAULT_LANG;

/// Cut labeled and unlabeled windows into .npy tensors.
#[derive(clap::Args)]
pub struct Args {
    #[arg(help = crate::cli::DATASET_HELP)]
    pub dataset: PathBuf,
    /// Output folder; the windows go to OUT/windows/ (refused if it holds windows already,
    /// unless --force)
    #[arg(long)]
    pub out: PathBuf,
    /// Feature groups, in tensor order: ro, so, rso, tcp, joints, gripper, action, rel_action,
    /// rel_action6, scene_diff (scaled), scene_diff_raw
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "tcp,rel_action6,scene_diff"
    )]
    pub features: Vec<String>,
    /// Frames per labeled window, ending where the annotation ends
    #[arg(long, default_value_t = 64)]
    pub labeled_len: u64,
    /// Frames per unlabeled window
    #[arg(long, default_value_t = 1024)]
    pub unlabeled_len: u64,
    /// Frames between unlabeled window starts
    #[arg(long, default_value_t = 1024)]
    pub stride: u64,
    /// Keep the last, shorter unlabeled window of an episode, padded (repeating its last frame)
    #[arg(long)]
    pub keep_tail: bool,
    /// Splits (default: all present)
    #[arg(long, value_delimiter = ',')]
    pub splits: Vec<String>,
    /// Scene-diff convention: backward (so_t - so_{t-1}) or forward (so_{t+1} - so_t)
    #[arg(long, value_enum, default_value = "backward")]
    pub scene_diff: DiffDirection,
    /// z-score every feature with this stats.json (from `calvin-tool stats`); std 0 counts as 1
    #[arg(long)]
    pub normalize: Option<PathBuf>,
    /// Order of the three blocks' SO columns: by colour, or as CALVIN stores each scene's slots
    #[arg(long, value_enum, default_value = "colour")]
    pub block_order: BlockOrder,
    /// Language folder of the labels
    #[arg(long, default_value = DEFAULT_LANG)]
    pub lang_folder: String,
    /// Replace the windows an earlier run wrote into OUT (per its features.json), once the new
    /// ones are complete
    #[arg(long)]
    pub force: bool,
    /// Write a tensor with no windows instead of failing (when no episode is as long as
    /// --unlabeled-len, or a split has no annotations)
    #[arg(long)]
    pub allow_empty: bool,
    /// Leave out missing or corrupt frames (episodes are cut around them, so no window spans a
    /// gap) and list them in OUT/windows/problems.json
    #[arg(long)]
    pub skip_bad: bool,
    #[arg(long, value_name = "N", value_parser = crate::cli::positive, help = shard::NUM_SHARDS_HELP)]
    pub num_shards: Option<usize>,
    /// Which shard this run writes, 0..N-1 (with --num-shards)
    #[arg(long, value_name = "I")]
    pub shard_index: Option<usize>,
    /// No progress bar, no summary line
    #[arg(long, short)]
    pub quiet: bool,
}

pub fn run(a: Args, read: &ReadOptions) -> Result<ExitCode> {
    windows::run(&Request {
        dataset: a.dataset,
        out: a.out,
        features: a.features,
        labeled_len: a.labeled_len,
        unlabeled_len: a.unlabeled_len,
        stride: a.stride,
        keep_tail: a.keep_tail,
        splits: a.splits,
        scene_diff: a.scene_diff,
        normalize: a.normalize,
        block_order: a.block_order,
        lang_folder: a.lang_folder,
        force: a.force,
        allow_empty: a.allow_empty,
        skip_bad: a.skip_bad,
        num_shards: a.num_shards,
        shard_index: a.shard_index,
        quiet: a.quiet,
        read: read.clone(),
    })?;
    Ok(ExitCode::SUCCESS)
}
