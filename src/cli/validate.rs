//! `calvin-tool validate DATASET [--headers-only] [--quiet]`
//!
//! Checks that every frame of every episode opens and holds the ten keys with the documented
//! dtype and shape (decoding each member, so zip CRCs and lengths are verified; `--headers-only`
//! reads just the npy headers), that every annotation window lies inside one episode, and that
//! `scene_info.npy` covers every training episode, that no frame's state appears in two splits
//! (derive/defects.rs; not with `--headers-only`). Prints every problem with its file and exits
//! 0 only when there is none (1 with problems, 2 when the dataset cannot be read at all).
//! For our MCAP or Parquet output it reads every episode back through the source.
//! This module parses the flags and prints; `crate::pipeline::validate` checks.

use std::path::PathBuf;
use std::process::ExitCode;

use crate::error::Result;
use crate::pipeline::validate::{self, Request};
use crate::source::ReadOptions;

/// Check every frame and side file of a CALVIN dataset.
#[derive(clap::Args)]
pub struct Args {
    #[arg(help = crate::cli::DATASET_HELP)]
    pub dataset: PathBuf,
    /// Only parse each member's npy header (fast); the default decodes every member
    #[arg(long)]
    pub headers_only: bool,
    /// No progress bar
    #[arg(long, short)]
    pub quiet: bool,
}

pub fn run(a: Args, read: &ReadOptions) -> Result<ExitCode> {
    let found = validate::run(&Request {
        dataset: a.dataset,
        headers_only: a.headers_only,
        quiet: a.quiet,
        read: read.clone(),
    })?;
    let (problems, frames, splits) = (&found.problems, found.frames, &found.splits);
    for p in problems {
        say!("{p}")?;
    }
    if problems.is_empty() {
        crate::note!(
            "ok: {frames} frames in {} checked, no problems",
            splits.join(" + ")
        );
        Ok(ExitCode::SUCCESS)
    } else {
        crate::note!(
            "{} problems in {frames} frames ({})",
            problems.len(),
            splits.join(" + ")
        );
        Ok(ExitCode::from(1))
    }
}
