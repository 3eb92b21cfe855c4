//! `merge` of a sharded `--to rlds`: each shard wrote its share of every split's episodes in
//! files numbered within the shard, and a record (`calvin_shard.json`: its files' example
//! counts, its statistics' exact sums, with their values in `calvin_shard_values.npy`). The
//! merged builder directory holds every shard's files in shard order, renumbered
//! `-NNNNN-of-MMMMM` over the split, and the single run's `dataset_info.json`,
//! `features.json` and `dataset_statistics.json`. The TFRecords are linked, never re-encoded.

use std::path::{Path, PathBuf};

use serde_json::Value;

use super::{builder_dir, file_name, stats, write_info, SHARD_JSON};
use crate::error::{Error, IoContext, Result};
use crate::fsx::link_or_copy;
use crate::sink::Written;

fn read_json(p: &Path) -> Result<Value> {
    let b = std::fs::read(p).at(p)?;
    serde_json::from_slice(&b).map_err(|e| Error::new(p, format!("not JSON: {e}")))
}

/// Whether a shard's manifest lists RLDS files.
pub fn in_manifest(doc: &Value) -> bool {
    doc["files"]
        .as_array()
        .into_iter()
        .flatten()
        .any(|f| f["path"].as_str().is_some_and(|p| p.starts_with("rlds/")))
}

/// Merge the shards (their folders, in shard order) into `out` (the merge's staging folder).
pub fn merge(shards: &[PathBuf], out: &Path) -> Result<Vec<Written>> {
    let dst = builder_dir(out);
    crate::fsx::create_dir_all(&dst)?;
    let recs: Vec<(PathBuf, Value)> = shards
        .iter()
        .map(|s| {
            let root = builder_dir(s);
            let p = root.join(SHARD_JSON);
            if !p.is_file() {
                return Err(Error::new(
                    &root,
                    format!("has no {SHARD_JSON}: not a sharded --to rlds output; rerun that shard with --force"),
                ));
            }
            Ok((root, read_json(&p)?))
        })
        .collect::<Result<_>>()?;
    // The splits in the first shard's order (every shard records every split it was given).
    let names: Vec<String> = recs[0].1["splits"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|s| s["name"].as_str().map(String::from))
        .collect();
    let mut written = Vec::new();
    let mut info = Vec::new();
    let mut totals = stats::Totals::new();
    for name in &names {
        // (root, local index, local count, examples) of every file, in shard then file order
        let mut parts: Vec<(PathBuf, usize, usize, u64)> = Vec::new();
        for (root, rec) in &recs {
            let split = rec["splits"]
                .as_array()
                .into_iter()
                .flatten()
                .find(|s| s["name"].as_str() == Some(name.as_str()))
                .ok_or_else(|| {
                    Error::new(
                        root.join(SHARD_JSON),
                        format!("has no split {name}: the shards were given different splits"),
                    )
                })?;
            let lengths: Vec<u64> = split["shardLengths"]
                .as_array()
                .into_iter()
                .flatten()
                .map(|n| {
                    n.as_u64().ok_or_else(|| {
                        Error::new(root.join(SHARD_JSON), "shardLengths: not a count")
                    })
                })
                .collect::<Result<_>>()?;
            for (i, &n) in lengths.iter().enumerate() {
                parts.push((root.clone(), i, lengths.len(), n));
            }
        }
        let count = parts.len();
        let mut lengths = Vec::with_capacity(count);
        let mut bytes = 0;
        for (k, (root, i, n, examples)) in parts.into_iter().enumerate() {
            let src = root.join(file_name(name, i, n));
            let to = dst.join(file_name(name, k, count));
            link_or_copy(&src, &to)?;
            let w = Written::of(&to, examples)?;
            bytes += w.bytes;
            lengths.push(examples);
            written.push(w);
        }
        info.push((name.clone(), lengths, bytes));
    }
    for (root, rec) in &recs {
        totals.absorb_shard(&rec["statistics"], &root.join(stats::SHARD_VALUES))?;
    }
    // features.json: the same in every shard (the same options and language folders)
    let first = recs[0].0.join("features.json");
    let want = std::fs::read(&first).at(&first)?;
    for (root, _) in &recs[1..] {
        let p = root.join("features.json");
        if std::fs::read(&p).at(&p)? != want {
            return Err(Error::new(
                &p,
                format!(
                    "differs from {}: the shards' features differ",
                    first.display()
                ),
            ));
        }
    }
    let features = dst.join("features.json");
    link_or_copy(&first, &features)?;
    written.push(Written::of(&features, 0)?);
    written.extend(write_info(&dst, &info, &mut totals)?);
    Ok(written)
}
