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

/// `dir/.name.tmp`: hidden (pyarrow, polars and duckdb skip dot-files), renamed when done.
/// Sinks write inside the run's staging folder ([`output::Output`]); durability (fsync of every
/// file and folder) is the commit's job, done once for all files when the run has succeeded.
pub fn temp_name(final_path: &Path) -> PathBuf {
    let name = final_path.file_name().expect("file name").to_string_lossy();
    final_path.with_file_name(format!(".{name}.tmp"))
}

/// Write JSON under a temporary name, then rename.
pub fn write_json(path: &Path, v: &serde_json::Value) -> crate::error::Result<()> {
    use crate::error::IoContext;
    let tmp = temp_name(path);
    std::fs::write(&tmp, serde_json::to_string_pretty(v).expect("json") + "\n").at(&tmp)?;
    std::fs::rename(&tmp, path).at(path)
}

/// Write text under a temporary name, then rename.
pub fn write_text(path: &Path, text: &str) -> crate::error::Result<()> {
    use crate::error::IoContext;
    let tmp = temp_name(path);
    std::fs::write(&tmp, text).at(&tmp)?;
    std::fs::rename(&tmp, path).at(path)
}
