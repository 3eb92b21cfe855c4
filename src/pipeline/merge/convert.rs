//! Convert shards merged: data files linked, the files every shard writes alike taken once,
//! each sink's own merge (LeRobot, CALVIN, RLDS) called, the manifest of the single run.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::pipeline::CONVERT;
use crate::sink::output::Output;
use crate::sink::write_json;

use super::*;

pub(super) fn merge_convert(shards: &[Loaded], out: &Output) -> Result<()> {
    let dir = out.dir().to_path_buf();
    let first = &shards[0].doc;
    let splits: Vec<String> = first["splits"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|s| s.as_str().map(String::from))
        .collect();
    let rows_of = |l: &Loaded, rel: &str| -> u64 {
        l.doc["files"]
            .as_array()
            .into_iter()
            .flatten()
            .find(|f| f["path"] == rel)
            .and_then(|f| f["rows"].as_u64())
            .unwrap_or(0)
    };
    let mut listed = Vec::new();
    for split in &splits {
        crate::cancel::check()?;
        // In a single run's order: the split's MCAP files, then its Parquet parts.
        let mcap_prefix = format!("mcap/{split}/");
        for l in shards {
            for (rel, _, _) in files(&l.doc)
                .iter()
                .filter(|(r, _, _)| r.starts_with(&mcap_prefix))
            {
                let dst = dir.join(rel);
                if dst.exists() {
                    return Err(Error::new(
                        l.shard.dir.join(rel),
                        "is in two shards: their frames overlap",
                    ));
                }
                link_or_copy(&l.shard.dir.join(rel), &dst)?;
                listed.push(file_entry(out, &dst, rows_of(l, rel))?);
            }
        }
        // LeRobot: each shard's share of the split's episodes joined (src/sink/lerobot/merge.rs).
        let lr_prefix = format!("lerobot/{split}/");
        let lr: Vec<(PathBuf, Vec<(String, u64)>)> = shards
            .iter()
            .map(|l| {
                let f = files(&l.doc).into_iter().map(|(r, _, _)| r);
                let mine = f.filter(|r| r.starts_with(&lr_prefix));
                let rows = mine.map(|r| (r.clone(), rows_of(l, &r)));
                (l.shard.dir.clone(), rows.collect())
            })
            .collect();
        if lr.iter().any(|(_, f)| !f.is_empty()) {
            for w in crate::sink::lerobot::merge::merge_split(&lr, split, &dir)? {
                listed.push(file_entry(out, Path::new(&w.path), w.rows)?);
            }
        }
        // CALVIN's layout (--to calvin): frames are files, moved as they are (linked); the side
        // files are the whole split's in every shard, one copy taken.
        let calvin_prefix = format!("calvin/{split}/");
        let is_frame = |r: &str| {
            r.rsplit('/')
                .next()
                .and_then(crate::source::calvin::npz::frame_id)
                .is_some()
        };
        for l in shards {
            for (rel, _, _) in files(&l.doc)
                .iter()
                .filter(|(r, _, _)| r.starts_with(&calvin_prefix) && is_frame(r))
            {
                let dst = dir.join(rel);
                if dst.exists() {
                    return Err(Error::new(
                        l.shard.dir.join(rel),
                        "is in two shards: their frames overlap",
                    ));
                }
                link_or_copy(&l.shard.dir.join(rel), &dst)?;
                listed.push(file_entry(out, &dst, rows_of(l, rel))?);
            }
        }
        let sides: Vec<String> = files(first)
            .into_iter()
            .map(|(r, _, _)| r)
            .filter(|r| r.starts_with(&calvin_prefix) && !is_frame(r))
            .collect();
        for rel in sides {
            listed.push(one_copy(shards, &rel, out, rows_of(&shards[0], &rel))?);
        }
        let pq_prefix = format!("parquet/frames/split={split}/");
        let mut part = 0;
        for l in shards {
            let mut parts: Vec<String> = files(&l.doc)
                .into_iter()
                .map(|(r, _, _)| r)
                .filter(|r| r.starts_with(&pq_prefix))
                .collect();
            parts.sort();
            for rel in parts {
                let dst = dir.join(format!("{pq_prefix}part-{part:05}.parquet"));
                link_or_copy(&l.shard.dir.join(&rel), &dst)?;
                listed.push(file_entry(out, &dst, rows_of(l, &rel))?);
                part += 1;
            }
        }
    }
    // RLDS (--to rlds): every shard's TFRecords renumbered over each split, and the single run's
    // dataset_info.json and statistics (src/sink/rlds/merge.rs).
    if shards
        .iter()
        .any(|l| crate::sink::rlds::merge::in_manifest(&l.doc))
    {
        let dirs: Vec<PathBuf> = shards.iter().map(|l| l.shard.dir.clone()).collect();
        for w in crate::sink::rlds::merge::merge(&dirs, &dir)? {
            listed.push(file_entry(out, Path::new(&w.path), w.rows)?);
        }
    }
    // The dataset-wide tables: every shard wrote the same ones; one copy.
    for name in [
        "episodes.parquet",
        "annotations.parquet",
        "task_embeddings.parquet",
        "problems.json",
    ] {
        let rel = if name == "problems.json" {
            name.to_string()
        } else {
            format!("parquet/{name}")
        };
        if !files(first).iter().any(|(r, _, _)| *r == rel) {
            continue;
        }
        listed.push(one_copy(shards, &rel, out, rows_of(&shards[0], &rel))?);
    }
    let doc = merged_doc(first, shards, listed);
    write_json(&dir.join(CONVERT.manifest), &doc)
}
