//! `stats`: column statistics of one split (docs/windows.md), exact and mergeable, read through
//! the pipeline's reading half ([`super::stream`]).

use std::path::PathBuf;

use rayon::prelude::*;
use serde_json::json;

use super::shard::{self, Cuts, Plan};
use super::stream;
use super::{STATS as SPEC, STATS_VALUES as VALUES};
use crate::derive::features;
use crate::derive::stats::{self, Column, Meta, Partial};
use crate::error::{Error, Result};
use crate::model::BlockOrder;
use crate::progress;
use crate::schema::DiffDirection;
use crate::sink::npy::NpyWriter;
use crate::sink::output::Output;
use crate::sink::write_text;
use crate::source::calvin::npz;
use crate::source::ReadOptions;

/// One stats run: the flags of `calvin-tool stats` (cli/stats.rs documents each).
pub struct Request {
    pub dataset: PathBuf,
    pub out: PathBuf,
    pub split: Option<String>,
    pub scene_diff: DiffDirection,
    pub block_order: BlockOrder,
    pub calvin_yaml: bool,
    pub quiet: bool,
    pub force: bool,
    pub skip_bad: bool,
    pub num_shards: Option<usize>,
    pub shard_index: Option<usize>,
    /// How DATASET is read (the reading flags every command shares).
    pub read: ReadOptions,
}

/// Describe one split of `a.dataset` into `a.out`.
pub fn run(a: &Request) -> Result<()> {
    let super::Source {
        shard,
        ds,
        problems,
    } = super::Source::open(
        super::SourceArgs {
            dataset: &a.dataset,
            out: &a.out,
            quiet: a.quiet,
            skip_bad: a.skip_bad,
            num_shards: a.num_shards,
            shard_index: a.shard_index,
            read: &a.read,
        },
        &npz::STATE,
        true,
    )?;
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
    let source = ds.source_path().display().to_string();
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
        return Ok(());
    };

    let mut cols: Vec<Column> = (0..fields.len()).map(|_| Column::default()).collect();
    let mut raw_scene: Vec<Partial> = vec![Partial::default(); 24];
    let pb = progress::bar(n_frames, &s.name, a.quiet);
    // Chunks of the pieces in frame order (each piece read with its neighbours for the diffs).
    stream::rows(
        s,
        &pieces,
        stream::PIPE_CHUNK,
        a.block_order,
        a.scene_diff,
        |_, frames, rows| {
            pb.inc(frames.len() as u64);
            // Columns are independent (and exact sums do not depend on order): one task each.
            cols.par_iter_mut().enumerate().for_each(|(j, c)| {
                c.values.reserve(rows.len());
                rows.iter().for_each(|r| c.add(r[j]));
            });
            raw_scene.par_iter_mut().enumerate().for_each(|(j, p)| {
                frames.iter().for_each(|f| p.add(f.scene_obs[j]));
            });
            Ok(())
        },
    )?;
    pb.finish_and_clear();
    super::warn_notes(&[s]);

    let out = Output::begin(&out_dir, SPEC, a.force)?;
    let mut files = vec![SPEC.manifest.to_string()];
    if a.calvin_yaml {
        files.push("statistics.yaml".into());
    }
    if a.skip_bad {
        files.push("stats_problems.json".into());
        super::write_problems(&out.dir().join("stats_problems.json"), &problems)?;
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
    super::report_skipped(&problems, &out_dir.join("stats_problems.json"));
    if !a.quiet {
        crate::note!(
            "wrote {} ({} columns over {n_frames} {} frames)",
            out_dir.join("stats.json").display(),
            fields.len(),
            s.name
        );
    }
    Ok(())
}
