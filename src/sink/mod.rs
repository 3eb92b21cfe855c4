//! Where frames go. Every sink writes under a temporary name and renames when complete.
pub mod lerobot;
pub mod mcap;
pub mod npy;
pub mod output;
pub mod parquet;
pub mod report;

use std::path::{Path, PathBuf};

use serde::Serialize;

/// A finished output file, for the manifest.
#[derive(Debug, Clone, Serialize)]
pub struct Written {
    pub path: String,
    pub rows: u64,
    pub bytes: u64,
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
