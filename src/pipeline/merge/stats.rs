//! Stats shards merged: recomputed from the exact partials and values, as the single run's.

use serde_json::json;

use crate::derive::stats::{self, Column, Meta, Partial};
use crate::error::{Error, Result};
use crate::pipeline::{STATS, STATS_VALUES};
use crate::sink::output::Output;
use crate::sink::{write_json, write_text};

use super::windows::NpyIn;
use super::*;

pub(super) fn merge_stats(shards: &[Loaded], out: &Output) -> Result<()> {
    let first = &shards[0].doc;
    let run = &first["shard"]["run"];
    let names: Vec<String> = first["columns"]
        .as_object()
        .map(|m| m.keys().cloned().collect())
        .unwrap_or_default();
    let mut cols: Vec<Column> = (0..names.len()).map(|_| Column::default()).collect();
    let mut raw_scene: Vec<Partial> = vec![Partial::default(); 24];
    for l in shards {
        crate::cancel::check()?;
        let p = l.shard.dir.join(STATS.manifest);
        for (j, n) in names.iter().enumerate() {
            let q = Partial::from_json(&l.doc["partials"][n])
                .ok_or_else(|| Error::new(&p, format!("no partial for column {n}")))?;
            cols[j].partial.merge(&q);
        }
        let raw = l.doc["raw_scene_partials"]
            .as_array()
            .cloned()
            .unwrap_or_default();
        if raw.len() != 24 {
            return Err(Error::new(&p, "no raw_scene_partials (not a stats shard)"));
        }
        for (j, r) in raw.iter().enumerate() {
            raw_scene[j].merge(
                &Partial::from_json(r).ok_or_else(|| Error::new(&p, "bad raw_scene_partials"))?,
            );
        }
        let v = NpyIn::open(&l.shard.dir.join(STATS_VALUES))?;
        let n = l.doc["frames"].as_u64().unwrap_or(u64::MAX);
        if v.header.descr != "<f8" || v.header.shape != [names.len() as u64, n] {
            return Err(Error::new(
                &v.path,
                format!(
                    "is {} {:?}, not <f8 [{}, {n}] as its stats.json says",
                    v.header.descr,
                    v.header.shape,
                    names.len()
                ),
            ));
        }
        let mut bytes = vec![0u8; (n * 8) as usize];
        for (j, c) in cols.iter_mut().enumerate() {
            v.read_at(j as u64 * n * 8, &mut bytes)?;
            c.values.extend(
                bytes
                    .chunks_exact(8)
                    .map(|b| f64::from_le_bytes(b.try_into().unwrap())),
            );
        }
    }
    let split = &run["splits"][0];
    let meta = Meta {
        split: split["name"].as_str().unwrap_or_default().to_string(),
        frames: split["frames"].as_u64().unwrap_or(0),
        episodes: split["episodes"].as_u64().unwrap_or(0) as usize,
        source: run["source"].as_str().unwrap_or_default().to_string(),
        fingerprint: run["split_fingerprint"]
            .as_str()
            .unwrap_or_default()
            .to_string(),
        scene_diff: run["scene_diff"].clone(),
        block_order: run["block_order"].clone(),
        skip_bad: false,
        problems: json!([]),
    };
    let got: u64 = cols.first().map_or(0, |c| c.values.len() as u64);
    if got != meta.frames {
        return Err(Error::new(
            &shards[0].shard.dir,
            format!(
                "the shards hold {got} frames of {}, which has {}",
                meta.split, meta.frames
            ),
        ));
    }
    let mut doc = stats::document(&meta, &names, &mut cols, &raw_scene);
    let mut files = vec![STATS.manifest.to_string()];
    if run["calvin_yaml"] == json!(true) {
        write_text(
            &out.dir().join("statistics.yaml"),
            &stats::calvin_yaml(&doc),
        )?;
        files.push("statistics.yaml".into());
    }
    doc["files"] = json!(files);
    write_json(&out.dir().join(STATS.manifest), &doc)
}
