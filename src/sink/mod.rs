//! Where frames go. Every sink writes under a temporary name and renames when complete.
//!
//! A convert output (MCAP, Parquet, LeRobot, CALVIN's npz layout, RLDS) is a [`Sink`]: the convert pipeline
//! (`crate::pipeline::convert`) opens the source, plans the run, begins the output transaction
//! and hands each sink one split at a time through a [`Feed`], which owns the reading threads, their
//! order and the parallel writers; the sink says what to write. A new output is a module here with
//! a `Sink` impl, and a `--to` value in `cli/convert.rs`.
pub mod calvin;
pub mod lerobot;
pub mod mcap;
pub mod npy;
pub mod output;
pub mod parquet;
pub mod report;
pub mod rlds;

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::derive::features::WIDTH;
use crate::error::Result;
use crate::model::{BlockOrder, Episode, Frame, Piece};
use crate::schema::DiffDirection;
use crate::source::calvin::npz::Key;
use crate::source::Split;
use output::Output;

/// What [`Feed::rows`] calls for each chunk: its episode, frames and their feature rows.
pub type RowsFn<'a> = dyn FnMut(&Episode, &[Frame], &[[f64; WIDTH]]) -> Result<()> + 'a;

/// What a sink is handed of one split: its frames, read by the pipeline.
pub trait Feed: Sync {
    /// The split, and this run's pieces of it (whole episodes, or a shard's share).
    fn split(&self) -> &Split;
    fn pieces(&self) -> &[Piece];
    /// A progress bar over `total` frames labelled `<split> <what>` (hidden under `--quiet` and
    /// when stderr is not a terminal).
    fn bar(&self, total: u64, what: &str) -> indicatif::ProgressBar;
    /// The source as outputs record it (its canonical path).
    fn source(&self) -> &str;
    /// The shard this run is, if any (a sink that cuts by its own units, LeRobot's episodes).
    fn shard(&self) -> Option<crate::model::Shard>;
    /// The pieces' frames in order with their feature rows, a chunk at a time, read ahead in
    /// parallel (`crate::pipeline::stream::rows`).
    fn rows(&self, order: BlockOrder, diff: DiffDirection, f: &mut RowsFn) -> Result<()>;
    /// `n` independent units (files) written in parallel, results in unit order
    /// (`crate::pipeline::stream::parallel`).
    fn parallel(
        &self,
        n: usize,
        write: &(dyn Fn(usize) -> Result<Written> + Sync),
    ) -> Result<Vec<Written>>;
}

/// One convert output.
pub trait Sink {
    /// Its folder in OUT, which `--force` replaces (and its `--to` name).
    fn target(&self) -> &'static str;
    /// The npz members it reads from every frame.
    fn keys(&self) -> Vec<Key>;
    /// Positions (the run's frames laid end to end) where a shard may be cut, if not anywhere:
    /// an MCAP file is never cut.
    fn cuts(&self, _splits: &[&Split]) -> Option<Vec<u64>> {
        None
    }
    /// Told the planned shard sizes (frames) before anything is read or written.
    fn planned(&self, _shard_frames: Option<&[u64]>) -> Result<()> {
        Ok(())
    }
    /// Told the selected splits once they are opened, before OUT is touched: a sink refuses
    /// here what it cannot write (`--to calvin`'s selection), so that an error leaves no OUT.
    fn check(&mut self, _splits: &[&Split]) -> Result<()> {
        Ok(())
    }
    /// Write one split under `out` (the staging folder), the files in manifest order.
    fn split(&mut self, feed: &dyn Feed, out: &Output) -> Result<Vec<Written>>;
    /// After every split: files about the whole run (Parquet's episode and annotation tables).
    fn finish(&mut self, _splits: &[&Split], _out: &Output) -> Result<Vec<Written>> {
        Ok(Vec::new())
    }
    /// Its own section of manifest.json, if any.
    fn manifest(&self) -> Option<(&'static str, serde_json::Value)> {
        None
    }
}

/// A finished output file, for the manifest.
#[derive(Debug, Clone, Serialize)]
pub struct Written {
    pub path: String,
    pub rows: u64,
    pub bytes: u64,
}

impl Written {
    /// A finished file as the manifest lists it: its size read back.
    pub fn of(path: &Path, rows: u64) -> Result<Written> {
        use crate::error::IoContext;
        Ok(Written {
            path: path.display().to_string(),
            rows,
            bytes: std::fs::metadata(path).at(path)?.len(),
        })
    }
}

/// `dir/.name.<random>.tmp`: hidden (pyarrow, polars and duckdb skip dot-files), renamed when done.
/// Sinks write inside the run's staging folder ([`output::Output`]); durability (fsync of every
/// file and folder) is the commit's job, done once for all files when the run has succeeded.
pub fn temp_name(final_path: &Path) -> PathBuf {
    crate::fsx::temp_name(final_path)
}

/// Write JSON under a temporary name, then rename.
pub fn write_json(path: &Path, v: &serde_json::Value) -> crate::error::Result<()> {
    use crate::error::IoContext;
    let tmp = temp_name(path);
    crate::fsx::write_new(
        &tmp,
        (serde_json::to_string_pretty(v).expect("json") + "\n").as_bytes(),
    )?;
    std::fs::rename(&tmp, path).at(path)
}

/// Write text under a temporary name, then rename.
pub fn write_text(path: &Path, text: &str) -> crate::error::Result<()> {
    use crate::error::IoContext;
    let tmp = temp_name(path);
    crate::fsx::write_new(&tmp, text.as_bytes())?;
    std::fs::rename(&tmp, path).at(path)
}
