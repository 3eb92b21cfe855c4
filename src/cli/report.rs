//! `calvin-tool report DATASET --out report.html [--bins 40] [--points 2000] [--skip-bad]`
//!
//! One self-contained HTML page about a dataset (docs/report.md): a summary (the numbers of
//! `info --json`), annotations per task and scene, a timeline of each split's recordings and
//! language windows, histograms and exact statistics of every RO, SO and relative-action column
//! per split (the numbers of `stats --split NAME`), top-view tracks of the TCP and the blocks per
//! scene, and the windows and few-shot splits DATASET holds. Reads the state members of every
//! frame once; inline SVG (plotters), no script, nothing fetched. Written atomically: an earlier
//! report stays as it was until the new one is complete. This module parses the flags;
//! `crate::pipeline::report` reads and writes.

use std::path::PathBuf;
use std::process::ExitCode;

use crate::error::Result;
use crate::pipeline::report::{self, Request};
use crate::source::ReadOptions;

/// A dataset report as one HTML page.
#[derive(clap::Args)]
pub struct Args {
    #[arg(help = crate::cli::DATASET_HELP)]
    pub dataset: PathBuf,
    /// The HTML file to write (e.g. OUT/report.html)
    #[arg(long)]
    pub out: PathBuf,
    /// Histogram bins per column
    #[arg(long, default_value_t = 40, value_parser = crate::cli::positive)]
    pub bins: usize,
    /// Most points drawn per object and scene in the top view
    #[arg(long, default_value_t = 2000, value_parser = crate::cli::positive)]
    pub points: usize,
    /// Leave out missing or corrupt frames and list them in the report
    #[arg(long)]
    pub skip_bad: bool,
    /// Replace a report an earlier run wrote
    #[arg(long)]
    pub force: bool,
    /// No progress bar, no summary line
    #[arg(long, short)]
    pub quiet: bool,
}

pub fn run(a: Args, read: &ReadOptions) -> Result<ExitCode> {
    let w = report::run(&Request {
        dataset: a.dataset,
        out: a.out.clone(),
        bins: a.bins,
        points: a.points,
        skip_bad: a.skip_bad,
        force: a.force,
        quiet: a.quiet,
        read: read.clone(),
    })?;
    if !a.quiet {
        crate::note!(
            "wrote {} ({} KB; {} frames of {} splits)",
            a.out.display(),
            w.bytes.div_ceil(1024),
            w.frames,
            w.splits
        );
    }
    crate::pipeline::report_skipped(&w.problems, &a.out);
    Ok(ExitCode::SUCCESS)
}
