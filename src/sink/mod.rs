//! Where frames go. Every sink writes under a temporary name and renames when complete.
pub mod mcap;
pub mod npy;
pub mod parquet;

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
/// Files are not fsynced, as numpy, pyarrow and polars do not: the rename guards against an
/// interrupted run, not against power loss (`sync` does), and an fsync per file made the writer
/// wait for the disk (8 ms of a 190 ms state-only convert, docs/BENCHMARKS.md).
pub fn temp_name(final_path: &Path) -> PathBuf {
    let name = final_path.file_name().expect("file name").to_string_lossy();
    final_path.with_file_name(format!(".{name}.tmp"))
}
