//! `calvin-tool merge SHARD_OUT... --out OUT [--force]`
//!
//! Joins the shards of a sharded `convert`, `windows` or `stats` run (`--num-shards N`, e.g. one
//! Slurm array task each) into exactly the output a single run writes: Parquet frames with the
//! same rows in the same order, one copy of the episode, annotation and task-embedding tables,
//! the MCAP files, windows in the single run's order with global window ids, and stats.json
//! (with exact quantiles) and statistics.yaml byte for byte. SHARD_OUT is a shard folder
//! (`shard-0003-of-0016`) or a folder holding them. Nothing is written unless every shard is
//! there once, complete, and from the same run (docs/cluster.md).

use std::path::PathBuf;
use std::process::ExitCode;

use crate::error::Result;
use crate::pipeline::merge;
use crate::source::ReadOptions;

/// Merge shards into one output, exactly as a single run writes it.
#[derive(clap::Args)]
pub struct Args {
    /// Shard folders (shard-IIII-of-NNNN) or the folder holding them (the sharded run's --out)
    #[arg(required = true, value_name = "SHARD_OUT")]
    pub shards: Vec<PathBuf>,
    /// Output folder (refused if it holds an earlier output of the same kind, unless --force)
    #[arg(long)]
    pub out: PathBuf,
    /// Replace the files an earlier run or merge wrote into OUT, once the merge is complete
    #[arg(long)]
    pub force: bool,
    /// No summary line
    #[arg(long, short)]
    pub quiet: bool,
}

pub fn run(a: Args, read: &ReadOptions) -> Result<ExitCode> {
    let kinds = merge::merge(&a.shards, &a.out, a.force, read)?;
    if !a.quiet {
        crate::note!(
            "merged the {} output of the shards into {}",
            kinds.join(", "),
            a.out.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}
