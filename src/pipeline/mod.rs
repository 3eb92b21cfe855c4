//! Runs beneath the cli: what each command owns in OUT, the convert pipeline ([`convert`]: a
//! source's frames to sinks), the reading half every frame-reading command shares ([`stream`]),
//! how a run is cut into shards, and how shards are merged back into exactly the single run's
//! output; the runs of `windows`, `stats`, `split`, `validate`, `dump` and `report`, each
//! called by its cli module with the flags parsed.
pub mod convert;
pub mod dump;
pub mod merge;
pub mod report;
pub mod shard;
pub mod split;
pub mod stats;
pub mod stream;
pub mod validate;
pub mod windows;

use std::path::Path;

use crate::error::Result;
use crate::sink::output::Spec;
use crate::sink::{write_json, Written};
use crate::source::skip::Problem;
use crate::source::{ReadOptions, Split};

/// convert's outputs in OUT; the manifest is moved into place last.
pub const CONVERT: Spec = Spec {
    manifest: "manifest.json",
    owns: &[
        "parquet",
        "mcap",
        "lerobot",
        "calvin",
        "rlds",
        "problems.json",
    ],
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

/// How a command that reads a DATASET's frames starts: its shard (if any), OUT refused inside
/// DATASET (`own_output`: as `refuse_out_inside`), a stream's options (`before_reading`), and
/// the dataset opened for `keys` (with `--skip-bad`, the frames it skips).
pub(crate) struct Source {
    pub shard: Option<crate::model::Shard>,
    pub ds: crate::source::Dataset,
    pub problems: Vec<Problem>,
}

/// The flags every reading command shares, as `Source::open` takes them.
pub(crate) struct SourceArgs<'a> {
    pub dataset: &'a Path,
    pub out: &'a Path,
    pub quiet: bool,
    pub skip_bad: bool,
    pub num_shards: Option<usize>,
    pub shard_index: Option<usize>,
    pub read: &'a ReadOptions,
}

impl Source {
    pub(crate) fn open(
        a: SourceArgs,
        keys: &[crate::source::calvin::npz::Key],
        own_output: bool,
    ) -> Result<Source> {
        let shard = shard::from_args(a.num_shards, a.shard_index, a.skip_bad)?;
        refuse_out_inside(a.dataset, a.out, own_output)?;
        let opts = before_reading(a.dataset, a.out, a.quiet, keys, shard.is_some(), a.read)?;
        let (ds, problems) =
            crate::source::Dataset::open_frames(a.dataset, a.skip_bad, keys, a.quiet, &opts)?;
        Ok(Source {
            shard,
            ds,
            problems,
        })
    }
}

/// `problems.json` of a `--skip-bad` run: what was left out and why (empty when nothing was).
/// DATASET `-` (an archive from a pipe): settled before the run reads it. The stream is read
/// once and keeps each frame's state vectors only, so outputs needing images are refused here
/// (before a byte is read), as are shards (each task would read the whole stream again, and
/// `merge` could not read it back); state rows spill beside OUT. The options to read it with:
/// `read` completed with where to spill and `quiet`.
pub(crate) fn before_reading(
    dataset: &Path,
    out: &Path,
    quiet: bool,
    keys: &[crate::source::calvin::npz::Key],
    sharded: bool,
    read: &ReadOptions,
) -> Result<ReadOptions> {
    let mut opts = read.clone();
    if dataset != Path::new("-") {
        return Ok(opts);
    }
    if sharded {
        return Err(crate::error::Error::new(
            dataset,
            "a stream cannot be sharded (every task would read all of it, and merge could not read it again): shard the .zip file itself",
        ));
    }
    let state = &crate::source::calvin::npz::STATE;
    let extra: Vec<&str> = keys
        .iter()
        .filter(|k| !state.iter().any(|s| s.name == k.name))
        .map(|k| k.name)
        .collect();
    if !extra.is_empty() {
        return Err(crate::error::Error::new(
            dataset,
            format!(
                "an archive read from a pipe keeps only each frame's state vectors, and this output also needs {}: give the .zip file (seekable), or pass --images none for state-only MCAP or LeRobot, --keys actions,rel_actions,robot_obs,scene_obs for --to calvin",
                extra.join(", ")
            ),
        ));
    }
    opts.spill_beside(out);
    opts.quiet = quiet;
    Ok(opts)
}

/// OUT inside DATASET (or equal to it) would write into the dataset being read, which no
/// command does (docs/reliability.md): refused by every command that writes, before reading.
/// With `own_output`, a DATASET that is calvin-tool's own output (Parquet or MCAP, no CALVIN
/// split marker) protects only the folders it is read from (`parquet/`, `mcap/`), so that
/// `windows out/D --out out/D` adds windows beside the convert output it reads; `convert`
/// (which would replace those folders) passes false and protects all of DATASET.
pub(crate) fn refuse_out_inside(dataset: &Path, out: &Path, own_output: bool) -> Result<()> {
    // A file (an archive, one MCAP) cannot hold OUT; a missing DATASET is the source's error.
    let Ok(ds) = dataset.canonicalize() else {
        return Ok(());
    };
    if !ds.is_dir() {
        return Ok(());
    }
    let calvin = std::iter::once(ds.clone())
        .chain(crate::source::SPLITS.iter().map(|s| ds.join(s)))
        .any(|d| d.join("ep_start_end_ids.npy").is_file());
    let mut protect: Vec<std::path::PathBuf> = Vec::new();
    if own_output && !calvin {
        protect.extend(
            ["parquet", "mcap"]
                .iter()
                .map(|d| ds.join(d))
                .filter(|d| d.is_dir()),
        );
    }
    if protect.is_empty() {
        protect.push(ds.clone());
    }
    // A split folder of a CALVIN root: the root is the download too.
    if let Some(root) = ds.parent().filter(|r| {
        calvin
            && crate::source::SPLITS
                .iter()
                .any(|s| r.join(s).join("ep_start_end_ids.npy").is_file())
    }) {
        protect.push(root.to_path_buf());
    }
    // OUT may not exist yet: its nearest existing ancestor, resolved, plus the rest.
    let mut existing = out.to_path_buf();
    let mut rest = Vec::new();
    while !existing.exists() {
        match (existing.file_name(), existing.parent()) {
            (Some(n), Some(p)) => {
                rest.push(n.to_owned());
                existing = if p.as_os_str().is_empty() {
                    ".".into()
                } else {
                    p.to_path_buf()
                };
            }
            _ => break,
        }
    }
    let mut full = existing.canonicalize().unwrap_or(existing);
    full.extend(rest.iter().rev());
    if let Some(p) = protect.iter().find(|p| full.starts_with(p)) {
        return Err(crate::error::Error::new(
            out,
            format!(
                "is inside the dataset being read ({}), which calvin-tool never writes into: choose an --out outside it",
                p.display()
            ),
        ));
    }
    Ok(())
}

pub fn write_problems(path: &Path, problems: &[Problem]) -> Result<Written> {
    let frames: u64 = problems
        .iter()
        // Frames only: the `archive` and `side file` lines name no frame, an annotation's
        // frames stay in the output.
        .filter(|p| matches!(p.kind, "frames" | "episode"))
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
pub fn report_skipped(problems: &[Problem], path: &Path) {
    if problems.is_empty() {
        return;
    }
    let first = &problems[0];
    crate::note!(
        "warning: --skip-bad left out {} bad frame ranges, episodes or annotations (first: {}: {}); see {}",
        problems.len(),
        first.file,
        first.reason,
        path.display()
    );
}

/// Warnings about side files that do not stop a run (an unparseable statistics.yaml). Printed
/// under `--quiet` too: it quiets progress and summaries, not what is wrong with the data.
pub fn warn_notes(splits: &[&Split]) {
    for s in splits {
        for w in &s.warnings {
            crate::note!("warning: {w}");
        }
    }
}
