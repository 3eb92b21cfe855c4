//! `calvin-tool dump DATASET [--splits training] [--episode N] [--block-order colour|raw]`
//!
//! DATASET may also be our MCAP (a file or a folder of them).
//!
//! Prints every frame as one JSON line: identity, the four raw vectors exactly as stored
//! (`robot_obs`, `scene_obs`, `actions`, `rel_actions`) and the SO vector in the chosen block
//! order. Floats print as the shortest text that parses back to the same f64, so the output
//! round-trips exactly (the tests compare it with numpy bit for bit). For debugging and pipes:
//! `calvin-tool dump D --episode 0 | jq .so`. This module parses the flags;
//! `crate::pipeline::dump` reads and prints.

use std::path::PathBuf;
use std::process::ExitCode;

use crate::error::Result;
use crate::model::BlockOrder;
use crate::pipeline::dump::{self, Request};
use crate::source::ReadOptions;

/// Print frames as JSON lines (exact values).
#[derive(clap::Args)]
pub struct Args {
    #[arg(help = crate::cli::DATASET_HELP)]
    pub dataset: PathBuf,
    /// Splits to print (default: all present)
    #[arg(long, visible_alias = "split", value_delimiter = ',')]
    pub splits: Vec<String>,
    /// Only this episode index (0-based, by start frame, per split: needs one split, e.g.
    /// --split training, when DATASET has two)
    #[arg(long)]
    pub episode: Option<usize>,
    /// Block order of the `so` field
    #[arg(long, value_enum, default_value = "colour")]
    pub block_order: BlockOrder,
}

pub fn run(a: Args, read: &ReadOptions) -> Result<ExitCode> {
    let req = Request {
        dataset: a.dataset,
        splits: a.splits,
        episode: a.episode,
        block_order: a.block_order,
        read: read.clone(),
    };
    dump::run(&req, std::io::stdout())?;
    Ok(ExitCode::SUCCESS)
}
