//! Runs beneath the cli: what each command owns in OUT, how a run is cut into shards, and how
//! shards are merged back into exactly the single run's output.
pub mod merge;
pub mod shard;

use crate::sink::output::Spec;

/// convert's outputs in OUT; the manifest is moved into place last.
pub const CONVERT: Spec = Spec {
    manifest: "manifest.json",
    owns: &["parquet", "mcap", "lerobot", "problems.json"],
};

/// windows' outputs in OUT; features.json is its manifest.
pub const WINDOWS: Spec = Spec {
    manifest: "windows/features.json",
    owns: &["windows"],
};

/// stats' outputs in OUT; stats.json is its manifest.
pub const STATS: Spec = Spec {
    manifest: "stats.json",
    owns: &["statistics.yaml", "stats_problems.json", "stats_values.npy"],
};

/// A stats shard's values: float64 `[columns, frames]`, columns in stats.json's order (exact
/// quantiles of the merged split need every value).
pub const STATS_VALUES: &str = "stats_values.npy";
