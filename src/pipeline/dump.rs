//! `dump`'s run: every frame of the splits (or of one episode) written as one JSON line, exact
//! (cli/dump.rs says what a line holds). A reader that goes away (`dump | head`) ends it as a
//! normal end.

use std::io::Write;
use std::path::PathBuf;

use serde_json::json;

use crate::error::{Error, Result};
use crate::model::BlockOrder;
use crate::source::{Dataset, ReadOptions};

/// One dump run, as the command parsed it.
pub struct Request {
    pub dataset: PathBuf,
    /// Splits to print (empty: all present).
    pub splits: Vec<String>,
    /// Only this episode index (per split).
    pub episode: Option<usize>,
    pub block_order: BlockOrder,
    /// How DATASET is read (the reading flags every command shares).
    pub read: ReadOptions,
}

/// Write the frames `req` names to `out`, a JSON line each.
pub fn run(req: &Request, out: impl Write) -> Result<()> {
    let ds = Dataset::open(&req.dataset, &req.read)?;
    let splits = ds.select(&req.splits)?;
    if let Some(i) = req.episode {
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
    let mut out = std::io::BufWriter::new(out);
    for s in splits {
        for ep in s
            .episodes
            .iter()
            .filter(|e| req.episode.is_none_or(|i| i == e.index))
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
                        "rel_actions": f.rel_actions, "so": f.so(ep.scene, req.block_order),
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
                return Ok(());
            }
        }
    }
    match out.flush() {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => {
            Err(Error::msg(format!("stdout: {e}")))
        }
        _ => Ok(()),
    }
}
