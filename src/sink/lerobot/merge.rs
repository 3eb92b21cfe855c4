//! LeRobot shards back into the single run's dataset (`calvin-tool merge`, docs/cluster.md).
//!
//! A shard holds its share of a split's episodes, numbered as in the whole dataset: its rows of
//! each data and episodes file under that file's name, its encoded video segments, and
//! `meta/calvin_shard.json` with its exact sums and, in `calvin_shard_values.npy`, its values.
//! Merging joins the pieces of each file in shard order, places the segments into video files
//! by the single run's rule ([`super::segments::Placer`]) and writes the episodes' video columns
//! from it, and computes stats.json from the joined sums and values: the single run's dataset.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, Float64Array, Int64Array, RecordBatch};
use serde_json::Value;

use super::segments::{segment_path, Encoded, Placer};
use super::{
    features_of, mib, stats, stats_json, video, Action, At, Totals, Version, FPS, SEGMENTS,
    SHARD_JSON, SHARD_VALUES,
};
use crate::error::{Error, IoContext, Result};
use crate::fsx::link_or_copy;
use crate::sink::parquet::TableWriter;
use crate::sink::{write_json, Written};

/// One shard's part of one split.
struct Part {
    root: PathBuf,
    rec: Value,
    /// Its files, relative to `root`, and their rows as its manifest lists them.
    files: Vec<(String, u64)>,
}

fn read_json(p: &Path) -> Result<Value> {
    let text = crate::fsx::read_input_text(p).at(p)?;
    serde_json::from_str(&text).map_err(|e| Error::new(p, format!("not valid JSON: {e}")))
}

/// The (value, count) runs of a shard's `calvin_shard_values.npy` (float64 `[n, 2]`), through the
/// fuzzed `.npy` reader of the source side.
pub(crate) fn read_runs(p: &Path) -> Result<Vec<(f64, u64)>> {
    let b = std::fs::read(p).at(p)?;
    let npy = crate::source::calvin::npy::Npy::parse(&b).map_err(|e| Error::new(p, e.detail))?;
    if npy.header.shape.len() != 2 || npy.header.shape[1] != 2 {
        return Err(Error::new(
            p,
            format!(
                "has shape {}, not the [n, 2] a LeRobot shard writes",
                npy.header.shape_str()
            ),
        ));
    }
    let v = npy.to_f64().map_err(|e| Error::new(p, e.detail))?;
    Ok(v.chunks_exact(2).map(|c| (c[0], c[1] as u64)).collect())
}

/// Each file's pieces in shard order, by the file's path below `prefix` (names sort in file
/// order: `chunk-NNN/file-NNN`).
fn pieces(parts: &[Part], prefix: &str) -> BTreeMap<String, Vec<(PathBuf, u64)>> {
    let mut m: BTreeMap<String, Vec<(PathBuf, u64)>> = BTreeMap::new();
    for p in parts {
        for (f, rows) in p.files.iter().filter(|f| f.0.starts_with(prefix)) {
            m.entry(f.clone())
                .or_default()
                .push((p.root.join(f), *rows));
        }
    }
    m
}

/// A Parquet file from its pieces' rows in order, each batch through `patch`.
fn join(
    srcs: &[(PathBuf, u64)],
    dst: &Path,
    row_group: usize,
    patch: &dyn Fn(&Path, RecordBatch) -> Result<RecordBatch>,
) -> Result<Written> {
    crate::fsx::create_dir_all(dst.parent().expect("a folder"))?;
    let schema = crate::source::parquet::read_schema(&srcs[0].0)?;
    let mut w = TableWriter::create(dst, schema, row_group)?;
    for (src, _) in srcs {
        crate::cancel::check()?;
        for b in crate::source::parquet::read_all(src)? {
            w.write(&patch(src, b)?)?;
        }
    }
    w.finish()
}

fn int_column<'a>(p: &Path, b: &'a RecordBatch, name: &str) -> Result<&'a Int64Array> {
    b.column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<Int64Array>())
        .ok_or_else(|| Error::new(p, format!("has no int64 column {name}")))
}

fn float_column<'a>(p: &Path, b: &'a RecordBatch, name: &str) -> Result<&'a Float64Array> {
    b.column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<Float64Array>())
        .ok_or_else(|| Error::new(p, format!("has no float64 column {name}")))
}

/// Each shard's data files hold the rows the plan gives it, and nothing else: as many rows as
/// its manifest says, frame numbers (`index`) continuing the shard before it without a gap,
/// and episodes of its own range only. The content hashes catch accidents, not edits (a shard
/// edited by hand can be rehashed): a data file swapped for another split's or shard's, or
/// rows dropped or repeated, is refused here. Reads two int64 columns of each file.
fn check_numbering(parts: &[Part]) -> Result<()> {
    let total = parts[0].rec["total_frames"].as_u64();
    let mut next = 0i64;
    for p in parts {
        let e = &p.rec["episodes"];
        let (lo, hi) = (e[0].as_i64().unwrap_or(0), e[1].as_i64().unwrap_or(0));
        let mut files: Vec<&(String, u64)> = p
            .files
            .iter()
            .filter(|f| f.0.starts_with("data/"))
            .collect();
        files.sort();
        for (f, rows) in files {
            let path = p.root.join(f);
            let mut n = 0u64;
            for b in crate::source::parquet::read_columns(&path, &["index", "episode_index"])? {
                let (ix, ep) = (
                    int_column(&path, &b, "index")?,
                    int_column(&path, &b, "episode_index")?,
                );
                for r in 0..b.num_rows() {
                    let (i, e) = (ix.value(r), ep.value(r));
                    if i != next {
                        return Err(Error::new(
                            &path,
                            format!("row {n} is frame {i} where the shards before it end at frame {next}: not this shard's data (a file of another split or shard?)"),
                        ));
                    }
                    if e < lo || e >= hi {
                        return Err(Error::new(
                            &path,
                            format!("row {n} belongs to episode {e}, outside this shard's episodes {lo}..{hi}: not this shard's data"),
                        ));
                    }
                    next += 1;
                    n += 1;
                }
            }
            if n != *rows {
                return Err(Error::new(
                    &path,
                    format!("has {n} rows, its shard's manifest says {rows}: damaged"),
                ));
            }
        }
    }
    if total.is_some_and(|t| t as i64 != next) {
        return Err(Error::new(
            &parts[parts.len() - 1].root,
            format!(
                "the shards' data holds {next} of the dataset's {} frames",
                total.unwrap_or(0)
            ),
        ));
    }
    Ok(())
}

/// Merge split `split` of the shards (`(shard folder, its files relative to it)`, in shard
/// order) into `out` (the merge's staging folder); returns the files written.
pub fn merge_split(
    shards: &[(PathBuf, Vec<(String, u64)>)],
    split: &str,
    out: &Path,
) -> Result<Vec<Written>> {
    let rel = format!("lerobot/{split}/");
    let mut parts = Vec::new();
    for (dir, files) in shards {
        let root = dir.join("lerobot").join(split);
        let p = root.join("meta").join(SHARD_JSON);
        if !p.is_file() {
            return Err(Error::new(
                &root,
                format!("has no meta/{SHARD_JSON}: not a sharded LeRobot export (or from an older calvin-tool); rerun that shard with --force"),
            ));
        }
        parts.push(Part {
            rec: read_json(&p)?,
            files: files
                .iter()
                .filter_map(|(f, rows)| Some((f.strip_prefix(&rel)?.to_string(), *rows)))
                .collect(),
            root,
        });
    }
    // The shards' episodes follow each other and make up the dataset.
    let total = parts[0].rec["total_episodes"].as_u64();
    let mut next = 0u64;
    let mut next_segment = None;
    for p in &parts {
        let e = &p.rec["episodes"];
        let (a, b) = (e[0].as_u64(), e[1].as_u64());
        if a != Some(next) || p.rec["total_episodes"].as_u64() != total {
            return Err(Error::new(
                &p.root,
                format!("holds LeRobot episodes {e} of {}, but the shards before it end at episode {next}: shards of different runs", p.rec["total_episodes"]),
            ));
        }
        next = b.unwrap_or(next);
        for s in p.rec["segments"].as_array().into_iter().flatten() {
            let i = s["index"].as_u64();
            if next_segment.is_some_and(|n| Some(n) != i) {
                return Err(Error::new(
                    &p.root,
                    "its video segments do not follow the previous shard's",
                ));
            }
            next_segment = i.map(|i| i + 1);
        }
    }
    if Some(next) != total {
        return Err(Error::new(
            &parts[parts.len() - 1].root,
            format!(
                "the shards hold {next} of {} LeRobot episodes",
                total.unwrap_or(0)
            ),
        ));
    }
    check_numbering(&parts)?;
    let first = &parts[0].rec;
    let video = first["video"].as_bool().unwrap_or(false);
    let action: Action = serde_json::from_value(first["action"].clone())
        .map_err(|_| Error::new(&parts[0].root, "its shard record names no action"))?;
    let depth = first["depth"].as_bool().unwrap_or(false);
    let feats = features_of(action, video, depth);
    let cams = super::cameras(depth);
    let version: Version = serde_json::from_value(first["version"].clone())
        .map_err(|_| Error::new(&parts[0].root, "its shard record names no LeRobot version"))?;
    let dst = out.join("lerobot").join(split);
    let mut written = Vec::new();

    // Videos: every segment placed by the single run's rule.
    let mut placed: Vec<BTreeMap<u64, (At, u64)>> = Vec::new();
    let mut video_info = Vec::new();
    if video {
        let limit = mib(first["video_files_size_in_mb"].as_f64().unwrap_or(200.0));
        let chunks = first["chunks_size"].as_u64().unwrap_or(1000);
        for (c, (name, key)) in cams.iter().enumerate() {
            let mut placer = Placer::new(&dst, name, version, limit, chunks, false);
            let mut at = BTreeMap::new();
            for p in &parts {
                for s in p.rec["segments"].as_array().into_iter().flatten() {
                    let i = s["index"].as_u64().unwrap_or(0);
                    let path = segment_path(&p.root.join(SEGMENTS).join(name), i as usize);
                    let bytes = std::fs::metadata(&path)
                        .map_err(|_| {
                            Error::new(
                                &path,
                                "is missing: the shard is incomplete; rerun it with --force",
                            )
                        })?
                        .len();
                    let seg = Encoded {
                        path,
                        bytes,
                        frames: s["frames"].as_u64().unwrap_or(0),
                        index: i as usize,
                    };
                    at.insert(i, placer.add(&seg)?);
                }
            }
            placer.close()?;
            let (w, h) = (key.shape[1] as u32, key.shape[0] as u32);
            video_info.push(match placer.first_file() {
                Some(f) => {
                    let vo = video::VideoOptions {
                        codec: String::new(),
                        pix_fmt: String::new(),
                        crf: 0,
                        gop: 0,
                        preset: None,
                    };
                    let mut v = video::probe(&f, &vo, w, h, FPS, super::is_depth(c));
                    // ffprobe unreadable: the shard's own record of the codec
                    if v["video.codec"] == "" {
                        v = first["info"]["features"][name]["info"].clone();
                    }
                    v
                }
                None => Value::Null,
            });
            written.append(&mut placer.written);
            placed.push(at);
        }
    }

    for (f, srcs) in pieces(&parts, "data/") {
        let d = dst.join(&f);
        if let [(src, rows)] = srcs.as_slice() {
            link_or_copy(src, &d)?;
            written.push(Written::of(&d, *rows)?);
        } else {
            written.push(join(&srcs, &d, 1 << 16, &|_, b| Ok(b))?);
        }
    }
    // The episodes' video columns: a shard wrote each episode's segment and its offset in it.
    let patch = |src: &Path, b: RecordBatch| -> Result<RecordBatch> {
        if !video {
            return Ok(b);
        }
        let len = int_column(src, &b, "length")?.clone();
        let mut cols: Vec<ArrayRef> = b.columns().to_vec();
        for (cam, (name, _)) in cams.iter().enumerate() {
            let seg = int_column(src, &b, &format!("videos/{name}/file_index"))?.clone();
            let within = float_column(src, &b, &format!("videos/{name}/from_timestamp"))?.clone();
            let mut chunk = Vec::with_capacity(b.num_rows());
            let mut file = Vec::with_capacity(b.num_rows());
            let mut from = Vec::with_capacity(b.num_rows());
            let mut to = Vec::with_capacity(b.num_rows());
            for r in 0..b.num_rows() {
                let (at, before) = placed[cam]
                    .get(&(seg.value(r) as u64))
                    .copied()
                    .ok_or_else(|| {
                        Error::new(
                            src,
                            format!(
                                "an episode's segment {} is in no shard's record",
                                seg.value(r)
                            ),
                        )
                    })?;
                let k = (within.value(r) * FPS as f64).round() as u64;
                let t = (before + k) as f64 / FPS as f64;
                chunk.push(at.chunk as i64);
                file.push(at.file as i64);
                from.push(t);
                to.push(t + len.value(r) as f64 / FPS as f64);
            }
            let schema = b.schema();
            let mut set = |col: &str, a: ArrayRef| -> Result<()> {
                let i = schema
                    .index_of(&format!("videos/{name}/{col}"))
                    .map_err(|e| Error::new(src, e.to_string()))?;
                cols[i] = a;
                Ok(())
            };
            set("chunk_index", Arc::new(Int64Array::from(chunk)))?;
            set("file_index", Arc::new(Int64Array::from(file)))?;
            set("from_timestamp", Arc::new(Float64Array::from(from)))?;
            set("to_timestamp", Arc::new(Float64Array::from(to)))?;
        }
        RecordBatch::try_new(b.schema(), cols).map_err(|e| Error::new(src, e.to_string()))
    };
    for (f, srcs) in pieces(&parts, "meta/episodes/") {
        written.push(join(
            &srcs,
            &dst.join(&f),
            super::tables::EPISODE_BATCH,
            &patch,
        )?);
    }
    // v2.1's episode lines: the shards' in order.
    for f in ["meta/episodes.jsonl", "meta/episodes_stats.jsonl"] {
        if version != Version::V21 {
            break;
        }
        let mut text = Vec::new();
        let mut rows = 0u64;
        for p in &parts {
            let src = p.root.join(f);
            let b = std::fs::read(&src).at(&src)?;
            rows += b.iter().filter(|&&c| c == b'\n').count() as u64;
            text.extend(b);
        }
        let d = dst.join(f);
        crate::fsx::create_dir_all(d.parent().expect("meta"))?;
        let text = String::from_utf8(text).map_err(|_| Error::new(&d, "not UTF-8"))?;
        crate::sink::write_text(&d, &text)?;
        written.push(Written::of(&d, rows)?);
    }
    // The dataset-wide tables: every shard wrote the same ones.
    let tasks = match version {
        Version::V30 => "meta/tasks.parquet",
        Version::V21 => "meta/tasks.jsonl",
    };
    for f in [tasks, "meta/calvin_annotations.parquet", "meta/calvin.json"] {
        let src = parts[0].root.join(f);
        let want = std::fs::read(&src).at(&src)?;
        for p in &parts[1..] {
            let other = p.root.join(f);
            if std::fs::read(&other).at(&other)? != want {
                return Err(Error::new(
                    &other,
                    format!(
                        "differs from {}: the shards saw different side files or options",
                        src.display()
                    ),
                ));
            }
        }
        let d = dst.join(f);
        link_or_copy(&src, &d)?;
        written.push(Written::of(&d, 0)?);
    }
    // stats.json from the joined exact sums and values.
    let mut totals = Totals::new(&feats);
    let mut images = vec![stats::Image::default(); if video { cams.len() } else { 0 }];
    for p in &parts {
        let runs = read_runs(&p.root.join("meta").join(SHARD_VALUES))?;
        let cols = p.rec["columns"].as_array().cloned().unwrap_or_default();
        totals
            .absorb_shard(&cols, &runs)
            .map_err(|e| Error::new(&p.root, e.detail))?;
        for (img, j) in images
            .iter_mut()
            .zip(p.rec["images"].as_array().into_iter().flatten())
        {
            let mut o = stats::Image {
                frames: j["frames"].as_u64().unwrap_or(0),
                ..Default::default()
            };
            for (h, jh) in o
                .hist
                .iter_mut()
                .zip(j["hist"].as_array().into_iter().flatten())
            {
                for (x, v) in h.iter_mut().zip(jh.as_array().into_iter().flatten()) {
                    *x = v.as_u64().unwrap_or(0);
                }
            }
            // a depth camera's exact sums (absent when the shard had none of its frames)
            let jd = &j["depth"];
            if jd["partial"]["count"].as_u64().unwrap_or(0) > 0 {
                let mut d = stats::Depth {
                    partial: crate::derive::stats::Partial::from_json(&jd["partial"]).ok_or_else(
                        || Error::new(&p.root, "its depth statistics are not readable"),
                    )?,
                    ..Default::default()
                };
                for (x, v) in d
                    .codes
                    .iter_mut()
                    .zip(jd["codes"].as_array().into_iter().flatten())
                {
                    *x = v.as_u64().unwrap_or(0);
                }
                o.depth = Some(Box::new(d));
            }
            img.absorb(&o);
        }
    }
    let total = totals.finish(&feats, &images);
    let meta = dst.join("meta");
    write_json(&meta.join("stats.json"), &stats_json(&feats, &total))?;
    let mut info = first["info"].clone();
    for ((name, _), vi) in cams.iter().zip(video_info) {
        info["features"][name]["info"] = vi;
    }
    write_json(&meta.join("info.json"), &info)?;
    for f in ["stats.json", "info.json"] {
        written.push(Written::of(&meta.join(f), 0)?);
    }
    Ok(written)
}
