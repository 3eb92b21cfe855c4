//! `calvin-tool stats DATASET --out OUT [--split training] [--scene-diff backward|forward]
//!  [--block-order colour|raw] [--calvin-yaml] [--num-shards N --shard-index I]`
//!
//! For every numeric frame column (RO, SO, actions, relative actions, raw and scaled scene
//! diffs) over one split (training by default): count, mean, std (population, ddof 0, as numpy
//! and CALVIN), min, max, and exact 1/10/50/90/99 % quantiles (numpy's `linear`). Writes
//! `OUT/stats.json`: `{"split", "frames", "columns": {name: {count, mean, std, min, max, q01,
//! q10, q50, q90, q99}}, "partials": {name: exact mergeable sums}, ...}`. `--calvin-yaml` also
//! writes `OUT/statistics.yaml` in CALVIN's structure (robot_obs and scene_obs NormalizeVector
//! mean/std over CALVIN's raw vectors, act_min_bound/act_max_bound over `actions`).
//!
//! Sharded (`--num-shards`, docs/cluster.md): a shard describes its frames and keeps their
//! values (`stats_values.npy`, float64 `[columns, frames]`) so that `calvin-tool merge` gives the
//! single run's stats.json byte for byte, exact quantiles included.
//!
//! This module parses the flags; `crate::pipeline::stats` reads and writes.

use std::path::PathBuf;
use std::process::ExitCode;

use crate::error::Result;
use crate::model::BlockOrder;
use crate::pipeline::shard;
use crate::pipeline::stats::{self, Request};
use crate::schema::DiffDirection;
use crate::source::ReadOptions;

/// Column statistics (and CALVIN's statistics.yaml) over a split.
#[derive(clap::Args)]
pub struct Args {
    #[arg(help = crate::cli::DATASET_HELP)]
    pub dataset: PathBuf,
    /// Output folder: OUT/stats.json (and OUT/statistics.yaml with --calvin-yaml)
    #[arg(long)]
    pub out: PathBuf,
    /// The split to describe (default: training, or the one split DATASET has)
    #[arg(long)]
    pub split: Option<String>,
    /// Scene-diff convention of the diff columns: backward (diff_*, sdiff_*) or forward (fdiff_*, fsdiff_*)
    #[arg(long, value_enum, default_value = "backward")]
    pub scene_diff: DiffDirection,
    /// Block columns by colour (default) or in CALVIN's raw per-scene slot order
    #[arg(long, value_enum, default_value = "colour")]
    pub block_order: BlockOrder,
    /// Also write OUT/statistics.yaml in CALVIN's own structure
    #[arg(long)]
    pub calvin_yaml: bool,
    /// No progress bar, no summary line
    #[arg(long, short)]
    pub quiet: bool,
    /// Replace the stats.json (and statistics.yaml) an earlier run wrote into OUT
    #[arg(long)]
    pub force: bool,
    /// Leave out missing or corrupt frames and list them in OUT/stats_problems.json
    #[arg(long)]
    pub skip_bad: bool,
    #[arg(long, value_name = "N", value_parser = crate::cli::positive, help = shard::NUM_SHARDS_HELP)]
    pub num_shards: Option<usize>,
    /// Which shard this run writes, 0..N-1 (with --num-shards)
    #[arg(long, value_name = "I")]
    pub shard_index: Option<usize>,
}

pub fn run(a: Args, read: &ReadOptions) -> Result<ExitCode> {
    stats::run(&Request {
        dataset: a.dataset,
        out: a.out,
        split: a.split,
        scene_diff: a.scene_diff,
        block_order: a.block_order,
        calvin_yaml: a.calvin_yaml,
        quiet: a.quiet,
        force: a.force,
        skip_bad: a.skip_bad,
        num_shards: a.num_shards,
        shard_index: a.shard_index,
        read: read.clone(),
    })?;
    Ok(ExitCode::SUCCESS)
}
