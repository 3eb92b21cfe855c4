//! `calvin-tool stats DATASET --out OUT [--split training] [--scene-diff backward|forward]
//!  [--block-order colour|raw] [--calvin-yaml] [--num-shards N --shard-index I]`
//!
//! For every numeric frame column (RO, SO, actions, relative actions, raw and scaled scene
//! diffs) over one split (training by default): count, mean, std (population, ddof 0, as numpy
//! and CALVIN), min, max, and exact 1/10/50/90/99 % quantiles (numpy's `linear`). Writes
//! `OUT/stats.json`: `{"split", "frames", "columns": {name: {count, mean, std, min, max, q01,
//! q10, q50, q90, q99}}, "partials": {name: exact mergeable sums}, ...}`. `--calvin-yaml` also
//! writes `OUT/statistics.yaml` in CALVIN's structure (robot_obs and scene_obs NormalizeVector
//! mean/std over CALVIN's raw vectors, act_min_bound/act_max_bound over `actions`).
//!
//! Sharded (`--num-shards`, docs/cluster.md): a shard describes its frames and keeps their
//! values (`stats_values.npy`, float64 `[columns, frames]`) so that `calvin-tool merge` gives the
//! single run's stats.json byte for byte, exact quantiles included.

use std::path::PathBuf;
use std::process::ExitCode;

use rayon::prelude::*;
use serde_json::json;

use crate::derive::features;
use crate::derive::stats::{self, Column, Meta, Partial};
use crate::error::{Error, Result};
use crate::model::BlockOrder;
use crate::pipeline::shard::{self, Cuts, Plan};
use crate::pipeline::{STATS as SPEC, STATS_VALUES as VALUES};
use crate::progress;
use crate::schema::DiffDirection;
use crate::sink::npy::NpyWriter;
use crate::sink::output::Output;
use crate::sink::write_text;
use crate::source::calvin::npz;
use crate::source::Dataset;

/// Column statistics (and CALVIN's statistics.yaml) over a split.
#[derive(clap::Args)]
pub struct Args {
    #[arg(help = crate::cli::DATASET_HELP)]
    pub dataset: PathBuf,
    /// Output folder: OUT/stats.json (and OUT/statistics.yaml with --calvin-yaml)
    #[arg(long)]
    pub out: PathBuf,
    /// The split to describe (default: training, or the one split DATASET has)
    #[arg(long)]
    pub split: Option<String>,
    /// Scene-diff convention of the diff columns: backward (diff_*, sdiff_*) or forward (fdiff_*, fsdiff_*)
    #[arg(long, value_enum, default_value = "backward")]
    pub scene_diff: DiffDirection,
    /// Block columns by colour (default) or in CALVIN's raw per-scene slot order
    #[arg(long, value_enum, default_value = "colour")]
    pub block_order: BlockOrder,
    /// Also write OUT/statistics.yaml in CALVIN's own structure
    #[arg(long)]
    pub calvin_yaml: bool,
    /// No progress bar, no summary line
    #[arg(long, short)]
    pub quiet: bool,
    /// Replace the stats.json (and statistics.yaml) an earlier run wrote into OUT
    #[arg(long)]
    pub force: bool,
    /// Leave out missing or corrupt frames and list them in OUT/stats_problems.json
    #[arg(long)]
    pub skip_bad: bool,
    #[arg(long, value_name = "N", value_parser = crate::cli::positive, help = shard::NUM_SHARDS_HELP)]
    pub num_shards: Option<usize>,
    /// Which shard this run writes, 0..N-1 (with --num-shards)
    #[arg(long, value_name = "I")]
    pub shard_index: Option<usize>,
}

pub fn run(a: Args) -> Result<ExitCode> {
    let shard = shard::from_args(a.num_shards, a.shard_index, a.skip_bad)?;
    let (ds, problems) = Dataset::open_frames(&a.dataset, a.skip_bad, &npz::STATE, a.quiet)?;
    let s = match &a.split {
        Some(name) => ds.split(name).ok_or_else(|| {
            let have: Vec<&str> = ds.splits.iter().map(|s| s.name.as_str()).collect();
            Error::new(
                &ds.root,
                format!(
                    "no split {name:?} here (it has {}; choose one with --split)",
                    have.join(", ")
                ),
            )
        })?,
        None if ds.splits.len() == 1 => &ds.splits[0],
        None => ds.split("training").ok_or_else(|| {
            Error::new(&ds.root, "no training split here: choose one with --split")
        })?,
    };
    if s.episodes.is_empty() {
        return Err(Error::new(
            &s.dir,
            format!("split {} has no episodes", s.name),
        ));
    }
    let source = std::fs::canonicalize(&ds.root)
        .unwrap_or(ds.root.clone())
        .display()
        .to_string();
    let fields = features::all_fields(a.block_order, a.scene_diff);
    let names: Vec<String> = fields.iter().map(|f| f.name.clone()).collect();
    let plan = shard.map(|sh| Plan::new(&[s], sh, &Cuts::Anywhere));
    let pieces = shard::pieces(plan.as_ref(), 0, s);
    let n_frames: u64 = pieces.iter().map(|p| p.last - p.first + 1).sum();
    // A shard describes its own frames (merge describes the split's).
    let meta = Meta {
        split: s.name.clone(),
        frames: n_frames,
        episodes: pieces.len(),
        source: source.clone(),
        fingerprint: s.episodes_fingerprint(),
        scene_diff: json!(a.scene_diff),
        block_order: json!(a.block_order),
        skip_bad: a.skip_bad,
        problems: json!(problems),
    };
    let run = json!({
        "command": "stats", "version": env!("CARGO_PKG_VERSION"), "source": source,
        "split_fingerprint": s.episodes_fingerprint(),
        "scene_diff": a.scene_diff, "block_order": a.block_order, "calvin_yaml": a.calvin_yaml,
    });
    let Some((out_dir, shard_doc)) =
        shard::target(&a.out, plan.as_ref(), &[s], run, SPEC.manifest, a.force)
    else {
        return Ok(ExitCode::SUCCESS);
    };

    let mut cols: Vec<Column> = (0..fields.len()).map(|_| Column::default()).collect();
    let mut raw_scene: Vec<Partial> = vec![Partial::default(); 24];
    let pb = progress::bar(n_frames, &s.name, a.quiet);
    for p in &pieces {
        let (ep, first, last) = (&s.episodes[p.episode], p.first, p.last);
        // A piece cut inside its episode is read with its neighbours (their diffs).
        let (lo, frames) = s.frames_around(ep, first, last)?;
        pb.inc(last - first + 1);
        let rows = features::episode_rows(&frames, ep.scene, a.block_order, a.scene_diff);
        let (skip, take) = ((first - lo) as usize, (last - first + 1) as usize);
        let (rows, frames) = (&rows[skip..skip + take], &frames[skip..skip + take]);
        // Columns are independent (and exact sums do not depend on order): one task each.
        cols.par_iter_mut().enumerate().for_each(|(j, c)| {
            c.values.reserve(rows.len());
            rows.iter().for_each(|r| c.add(r[j]));
        });
        raw_scene.par_iter_mut().enumerate().for_each(|(j, p)| {
            frames.iter().for_each(|f| p.add(f.scene_obs[j]));
        });
    }
    pb.finish_and_clear();
    crate::cli::warn_notes(&[s]);

    let out = Output::begin(&out_dir, SPEC, a.force)?;
    let mut files = vec![SPEC.manifest.to_string()];
    if a.calvin_yaml {
        files.push("statistics.yaml".into());
    }
    if a.skip_bad {
        files.push("stats_problems.json".into());
        crate::cli::write_problems(&out.dir().join("stats_problems.json"), &problems)?;
    }
    if shard_doc.is_some() {
        // The values themselves: exact quantiles of the merged split need every one.
        let path = out.dir().join(VALUES);
        let mut w = NpyWriter::create(&path, "<f8", &[cols.len() as u64, n_frames])?;
        for c in &cols {
            w.push_f64(&c.values)?;
        }
        w.finish()?;
        files.push(VALUES.into());
    }
    let mut doc = stats::document(&meta, &names, &mut cols, &raw_scene);
    if a.calvin_yaml {
        write_text(
            &out.dir().join("statistics.yaml"),
            &stats::calvin_yaml(&doc),
        )?;
    }
    doc["files"] = json!(files);
    if let Some(sd) = shard_doc {
        doc["shard"] = sd;
        doc["raw_scene_partials"] =
            json!(raw_scene.iter().map(|p| p.to_json()).collect::<Vec<_>>());
    }
    out.write_manifest(SPEC.manifest, doc)?;
    out.commit()?;
    crate::cli::report_skipped(&problems, &out_dir.join("stats_problems.json"));
    if !a.quiet {
        eprintln!(
            "wrote {} ({} columns over {n_frames} {} frames)",
            out_dir.join("stats.json").display(),
            fields.len(),
            s.name
        );
    }
    Ok(ExitCode::SUCCESS)
}
