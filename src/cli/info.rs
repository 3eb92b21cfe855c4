//! `calvin-tool info DATASET [--json]`
//!
//! What a CALVIN dataset holds: splits, episodes (ranges, lengths, scenes), annotations per task
//! in CALVIN's task order, the embedding width of each language folder, the npz keys of one frame
//! (dtype and shape), stray frames, gaps and problems. Reads the side files, the folder listing
//! and the npy headers of a single frame, so it answers in seconds on any split.
//! `--json` prints the document described in docs/info-json.md. This module parses the flags
//! and prints; `crate::source::describe` reads, `crate::sink::report::text` words the text.

use std::path::PathBuf;
use std::process::ExitCode;

use crate::error::Result;
use crate::sink::report::text;
use crate::source::describe;
use crate::source::ReadOptions;

/// Inspect a CALVIN dataset (side files and one frame).
#[derive(clap::Args)]
pub struct Args {
    #[arg(help = crate::cli::DATASET_HELP)]
    pub dataset: PathBuf,
    /// Print a machine-readable JSON document (see docs/info-json.md)
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args, read: &ReadOptions) -> Result<ExitCode> {
    let doc = describe::open(&a.dataset, read)?;
    if a.json {
        say!("{}", serde_json::to_string_pretty(&doc).expect("json"))?;
    } else {
        super::say_text(&text::info(&doc))?;
    }
    Ok(ExitCode::SUCCESS)
}
