//! `calvin-tool split DATASET --out OUT --n 1 [--n 2 --n 4] [--seed 0 ...] [--allow-short]`
//!
//! Few-shot training sets: N labeled training windows per task (34 classes), drawn uniformly
//! without replacement with the documented SplitMix64 shuffle of `derive/split.rs`, so the same
//! seed gives the same split on any machine and, for one seed, N=1 is inside N=2 inside N=4.
//! Window ids are those of `calvin-tool windows` (rows of `labeled.npy`). Writes
//! `OUT/splits/fewshot_n<N>_seed<S>.json` (+ `.parquet`) and `OUT/splits/eval.json` (every
//! validation labeled window). A task with fewer than N windows is an error unless
//! `--allow-short` (it then gives all it has); the report names the tasks.
//!
//! This module parses the flags; `crate::pipeline::split` draws and writes.

use std::path::PathBuf;
use std::process::ExitCode;

use crate::error::Result;
use crate::pipeline::split::{self, Request};
use crate::source::ReadOptions;
use crate::source::DEFAULT_LANG;

/// Few-shot splits of the labeled windows.
#[derive(clap::Args)]
pub struct Args {
    #[arg(help = crate::cli::DATASET_HELP)]
    pub dataset: PathBuf,
    /// Output folder (the splits go to OUT/splits/)
    #[arg(long)]
    pub out: PathBuf,
    /// Windows per task (1 or more); repeat for learning curves (--n 1 --n 2 --n 4)
    #[arg(long = "n", required = true, value_parser = crate::cli::positive, allow_hyphen_values = true)]
    pub n: Vec<usize>,
    /// Seeds (0 or more); repeat for several draws
    #[arg(long = "seed", default_values_t = [0u64])]
    pub seed: Vec<u64>,
    /// Give a task with fewer than N windows all it has instead of failing
    #[arg(long)]
    pub allow_short: bool,
    /// Language folder whose annotations are split (lang_annotations or lang_<model>)
    #[arg(long, default_value = DEFAULT_LANG)]
    pub lang_folder: String,
    /// Replace the splits an earlier run wrote into OUT (per splits/manifest.json)
    #[arg(long)]
    pub force: bool,
    /// No summary lines
    #[arg(long, short)]
    pub quiet: bool,
}

pub fn run(a: Args, read: &ReadOptions) -> Result<ExitCode> {
    split::run(&Request {
        dataset: a.dataset,
        out: a.out,
        n: a.n,
        seed: a.seed,
        allow_short: a.allow_short,
        lang_folder: a.lang_folder,
        force: a.force,
        quiet: a.quiet,
        read: read.clone(),
    })?;
    Ok(ExitCode::SUCCESS)
}
