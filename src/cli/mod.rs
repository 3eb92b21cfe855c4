//! One module per subcommand; each opens with what it does and owns its flags.
pub mod convert;
pub mod dump;
pub mod info;
pub mod merge;
pub mod report;
pub mod schema;
pub mod split;
pub mod stats;
pub mod validate;
pub mod windows;

use std::path::Path;

/// What every command takes as DATASET (one text for every `--help`).
pub const DATASET_HELP: &str = "CALVIN root (task_D_D, task_ABC_D, task_ABCD_D, calvin_debug_dataset) or one training/ or validation/ folder, our Parquet output (OUT of convert), or our MCAP (a .mcap file or a folder of them)";

use crate::error::Result;
use crate::sink::{write_json, Written};
use crate::source::skip::Problem;
use crate::source::Split;

/// `problems.json` of a `--skip-bad` run: what was left out and why (empty when nothing was).
pub(crate) fn write_problems(path: &Path, problems: &[Problem]) -> Result<Written> {
    let frames: u64 = problems
        .iter()
        .filter(|p| p.kind != "annotation")
        .map(|p| p.last_frame - p.first_frame + 1)
        .sum();
    write_json(
        path,
        &serde_json::json!({"frames_left_out": frames, "problems": problems}),
    )?;
    let bytes = std::fs::metadata(path).map_or(0, |m| m.len());
    Ok(Written {
        path: path.display().to_string(),
        rows: problems.len() as u64,
        bytes,
    })
}

/// One line on stderr when `--skip-bad` left something out.
pub(crate) fn report_skipped(problems: &[Problem], path: &Path) {
    if problems.is_empty() {
        return;
    }
    let first = &problems[0];
    eprintln!(
        "warning: --skip-bad left out {} bad frame ranges, episodes or annotations (first: {}: {}); see {}",
        problems.len(),
        first.file,
        first.reason,
        path.display()
    );
}

/// Warnings about side files that do not stop a run (an unparseable statistics.yaml). Printed
/// under `--quiet` too: it quiets progress and summaries, not what is wrong with the data.
pub(crate) fn warn_notes(splits: &[&Split]) {
    for s in splits {
        for w in &s.warnings {
            eprintln!("warning: {w}");
        }
    }
}

/// clap parser for sizes that must be above 0 (`--lerobot-data-file-mb`).
pub fn positive_f64(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(x) if x > 0.0 && x.is_finite() => Ok(x),
        _ => Err(format!("{s:?} is not a positive number")),
    }
}

/// clap parser for counts that must be 1 or more (`--n`), with a plain message for 0 and -1.
pub fn positive(s: &str) -> std::result::Result<usize, String> {
    match s.parse::<i64>() {
        Ok(n) if n >= 1 => Ok(n as usize),
        Ok(n) => Err(format!("must be 1 or more, got {n}")),
        Err(_) => Err(format!("must be a whole number of 1 or more, got {s:?}")),
    }
}
