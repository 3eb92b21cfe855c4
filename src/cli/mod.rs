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

/// What every command takes as DATASET (one text for every `--help`).
pub const DATASET_HELP: &str = "CALVIN root (task_D_D, task_ABC_D, task_ABCD_D, calvin_debug_dataset) or one training/ or validation/ folder, our Parquet output (OUT of convert), or our MCAP (a .mcap file or a folder of them)";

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
