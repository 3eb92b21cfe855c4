//! `calvin-tool dump DATASET [--splits training] [--episode N] [--block-order colour|raw]`
//!
//! DATASET may also be our MCAP (a file or a folder of them).
//!
//! Prints every frame as one JSON line: identity, the four raw vectors exactly as stored
//! (`robot_obs`, `scene_obs`, `actions`, `rel_actions`) and the SO vector in the chosen block
//! order. Floats print as the shortest text that parses back to the same f64, so the output
//! round-trips exactly (the tests compare it with numpy bit for bit). For debugging and pipes:
//! `calvin-tool dump D --episode 0 | jq .so`.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use serde_json::json;

use crate::error::{Error, Result};
use crate::model::BlockOrder;
use crate::source::Dataset;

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

pub fn run(a: Args) -> Result<ExitCode> {
    let ds = Dataset::open(&a.dataset)?;
    let splits = ds.select(&a.splits)?;
    if let Some(i) = a.episode {
        if splits.len() > 1 {
            return Err(Error::msg(format!(
                "--episode {i}: episode indices are per split and DATASET has {}: add --split {}",
                splits
                    .iter()
                    .map(|s| s.name.as_str())
                    .collect::<Vec<_>>()
                    .join(" and "),
                splits[0].name
            )));
        }
        if let Some(s) = splits.first().filter(|s| i >= s.episodes.len()) {
            return Err(Error::new(
                &ds.root,
                format!(
                    "no episode {i} in {} (it has {} episodes: 0 to {})",
                    s.name,
                    s.episodes.len(),
                    s.episodes.len().saturating_sub(1)
                ),
            ));
        }
    }
    let out = std::io::stdout();
    let mut out = std::io::BufWriter::new(out.lock());
    for s in splits {
        for ep in s
            .episodes
            .iter()
            .filter(|e| a.episode.is_none_or(|i| i == e.index))
        {
            let mut closed = false;
            s.for_each_chunk(ep, |frames| {
                for f in frames {
                    if closed {
                        break;
                    }
                    let line = json!({
                        "split": s.name, "scene": ep.scene.letter(), "episode": ep.index, "frame": f.frame,
                        "robot_obs": f.robot_obs, "scene_obs": f.scene_obs, "actions": f.actions,
                        "rel_actions": f.rel_actions, "so": f.so(ep.scene, a.block_order),
                    });
                    if let Err(e) = writeln!(out, "{line}") {
                        // `dump | head` closes the pipe early: that is a normal end, not an error.
                        if e.kind() != std::io::ErrorKind::BrokenPipe {
                            return Err(Error::msg(format!("stdout: {e}")));
                        }
                        closed = true;
                    }
                }
                Ok(())
            })?;
            if closed {
                return Ok(ExitCode::SUCCESS);
            }
        }
    }
    match out.flush() {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => {
            Err(Error::msg(format!("stdout: {e}")))
        }
        _ => Ok(ExitCode::SUCCESS),
    }
}
