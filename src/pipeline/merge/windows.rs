//! Windows shards merged: the index re-ordered into the single run's order and numbered again,
//! the values (npy) concatenated in that order.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Read;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use arrow::array::{Array, ArrayRef, Int64Array, RecordBatch, UInt32Array};
use serde_json::{json, Value};

use crate::derive::windows::INDEX_COLUMNS;
use crate::error::{Error, IoContext, Result};
use crate::pipeline::WINDOWS;
use crate::sink::npy::NpyWriter;
use crate::sink::output::Output;
use crate::sink::parquet::write_table;
use crate::sink::write_json;
use crate::source::calvin::npy;

use super::*;

/// A shard's `.npy`: its header and an open file to read rows from.
pub(super) struct NpyIn {
    pub(super) path: PathBuf,
    pub(super) file: File,
    pub(super) header: npy::Header,
    pub(super) row_bytes: u64,
}

impl NpyIn {
    pub(super) fn open(path: &Path) -> Result<NpyIn> {
        let mut file = crate::fsx::open_input(path).at(path)?;
        let mut head = vec![0u8; npy::MAX_HEADER + 12];
        let mut n = 0;
        while n < head.len() {
            let k = file.read(&mut head[n..]).at(path)?;
            if k == 0 {
                break;
            }
            n += k;
        }
        head.truncate(n);
        // The one checked npy header parser, and the one layout check (no products of our own).
        let header = npy::parse_header(&head).map_err(|e| Error::new(path, e.detail))?;
        let len = file.metadata().at(path)?.len();
        let (_, row) = header.table_layout(len).map_err(|e| Error::new(path, e))?;
        Ok(NpyIn {
            path: path.to_path_buf(),
            file,
            header,
            row_bytes: row,
        })
    }

    /// Every shard's tensor of one name must be the same table but for its rows: the same
    /// dtype and the same shape after the first dimension as shard 0's (`first`).
    pub(super) fn same_table_as(&self, first: &NpyIn) -> Result<()> {
        if self.header.descr != first.header.descr
            || self.header.shape.get(1..) != first.header.shape.get(1..)
        {
            return Err(Error::new(
                &self.path,
                format!(
                    "is a {} table of shape {}, but {} is {} of shape {}: shards of different windows or widths",
                    self.header.descr,
                    self.header.shape_str(),
                    first.path.display(),
                    first.header.descr,
                    first.header.shape_str()
                ),
            ));
        }
        Ok(())
    }

    pub(super) fn rows(&self) -> u64 {
        self.header.shape.first().copied().unwrap_or(0)
    }

    pub(super) fn read_at(&self, offset: u64, buf: &mut [u8]) -> Result<()> {
        self.file
            .read_exact_at(buf, self.header.data_offset as u64 + offset)
            .at(&self.path)
    }

    pub(super) fn row(&self, i: u64, buf: &mut Vec<u8>) -> Result<()> {
        buf.resize(self.row_bytes as usize, 0);
        self.read_at(i * self.row_bytes, buf)
    }
}

/// A shard `.npy` opened and read as the merge does, errors dropped (the `merge_npy` fuzz target).
#[doc(hidden)]
pub fn read_shard_npy(path: &Path) {
    let Ok(t) = NpyIn::open(path) else {
        return;
    };
    let _ = t.same_table_as(&t);
    let mut buf = Vec::new();
    for i in 0..t.rows().min(64) {
        let _ = t.row(i, &mut buf);
    }
}

pub(super) fn index_batch(path: &Path) -> Result<RecordBatch> {
    let batches = crate::source::parquet::read_all(path)?;
    let schema = crate::source::parquet::read_schema(path)?;
    arrow::compute::concat_batches(&schema, &batches).map_err(|e| Error::new(path, e.to_string()))
}

pub(super) fn merge_windows(shards: &[Loaded], out: &Output) -> Result<()> {
    let dir = out.dir().to_path_buf();
    let first = &shards[0].doc;
    let splits: Vec<String> = first["counts"]
        .as_object()
        .map(|m| m.keys().cloned().collect())
        .unwrap_or_default();
    let mut listed = Vec::new();
    let mut counts = serde_json::Map::new();
    let mut buf = Vec::new();
    for split in &splits {
        crate::cancel::check()?;
        let n_episodes = first["shard"]["run"]["splits"]
            .as_array()
            .into_iter()
            .flatten()
            .find(|s| s["name"].as_str() == Some(split.as_str()))
            .and_then(|s| s["episodes"].as_u64())
            .unwrap_or(0);
        let sdir = dir.join("windows").join(split);
        crate::fsx::create_dir_all(&sdir)?;
        let mut n_kind = BTreeMap::new();
        for kind in ["labeled", "unlabeled"] {
            // (sort key, shard, row): labeled windows in the single run's (episode, annotation)
            // order; unlabeled in shard order (shards are frame ranges in order).
            let mut rows: Vec<((i64, i64), usize, u64)> = Vec::new();
            let mut tensors = Vec::new();
            let mut labels = Vec::new();
            let mut index_npys = Vec::new();
            let mut tables = Vec::new();
            for (k, l) in shards.iter().enumerate() {
                let base = l.shard.dir.join("windows").join(split);
                let t = NpyIn::open(&base.join(format!("{kind}.npy")))?;
                if let Some(f) = tensors.first() {
                    t.same_table_as(f)?;
                }
                let ix = index_batch(&base.join(format!("{kind}_index.parquet")))?;
                let ipath = base.join(format!("{kind}_index.parquet"));
                if ix.num_rows() as u64 != t.rows() {
                    return Err(Error::new(
                        &ipath,
                        "has another number of rows than its tensor: damaged",
                    ));
                }
                let ep = crate::source::parquet::ints(&ipath, &ix, "episode")?;
                let ann = crate::source::parquet::ints(&ipath, &ix, "annotation")?;
                if let Some(i) = ep
                    .iter()
                    .position(|e| e.is_none_or(|e| e < 0 || e as u64 >= n_episodes))
                {
                    return Err(Error::new(
                        &ipath,
                        format!(
                            "row {i} names episode {:?}, but split {split} has {n_episodes} episodes: not this run's index",
                            ep[i]
                        ),
                    ));
                }
                for i in 0..ix.num_rows() {
                    let key = if kind == "labeled" {
                        (ep[i].unwrap_or(0), ann[i].unwrap_or(0))
                    } else {
                        (k as i64, i as i64)
                    };
                    rows.push((key, k, i as u64));
                }
                if kind == "labeled" {
                    let lab = NpyIn::open(&base.join("labeled_labels.npy"))?;
                    if lab.rows() != t.rows() || lab.header.shape.len() != 1 {
                        return Err(Error::new(
                            &lab.path,
                            "does not match labeled.npy (one label a window): damaged",
                        ));
                    }
                    if let Some(f) = labels.first() {
                        lab.same_table_as(f)?;
                    }
                    labels.push(lab);
                }
                let inpy = NpyIn::open(&base.join(format!("{kind}_index.npy")))?;
                if inpy.rows() != t.rows()
                    || inpy.header.descr != "<i8"
                    || inpy.row_bytes != 8 * INDEX_COLUMNS.len() as u64
                {
                    return Err(Error::new(
                        &inpy.path,
                        "does not match its tensor (rows or columns): damaged",
                    ));
                }
                // The two index files say the same of every window (episode, annotation).
                for i in 0..inpy.rows() {
                    inpy.row(i, &mut buf)?;
                    let v =
                        |c: usize| i64::from_le_bytes(buf[8 * c..8 * c + 8].try_into().expect("8"));
                    let (e, a) = (v(1), v(7));
                    if Some(e) != ep[i as usize] || ann[i as usize].is_some_and(|x| x != a) {
                        return Err(Error::new(
                            &inpy.path,
                            format!(
                                "row {i} says episode {e}, annotation {a}; {} says {:?}, {:?}: the two index files disagree",
                                ipath.display(),
                                ep[i as usize],
                                ann[i as usize]
                            ),
                        ));
                    }
                }
                index_npys.push(inpy);
                tensors.push(t);
                tables.push(ix);
            }
            rows.sort();
            let shape = &tensors[0].header.shape;
            let descr = tensors[0].header.descr.clone();
            let mut dims = vec![rows.len() as u64];
            dims.extend_from_slice(&shape[1..]);
            let path = sdir.join(format!("{kind}.npy"));
            let mut w = NpyWriter::create(&path, &descr, &dims)?;
            for &(_, k, i) in &rows {
                tensors[k].row(i, &mut buf)?;
                w.push_bytes(&buf)?;
            }
            w.finish()?;
            let mut written = vec![(path, rows.len() as u64)];
            if kind == "labeled" {
                let path = sdir.join("labeled_labels.npy");
                let mut w =
                    NpyWriter::create(&path, &labels[0].header.descr, &[rows.len() as u64])?;
                for &(_, k, i) in &rows {
                    labels[k].row(i, &mut buf)?;
                    w.push_bytes(&buf)?;
                }
                w.finish()?;
                written.push((path, rows.len() as u64));
            }
            // The index tables in the same order, `window` numbered again from 0.
            let path = sdir.join(format!("{kind}_index.npy"));
            let mut w = NpyWriter::create(&path, "<i8", &[rows.len() as u64, 8])?;
            for (n, &(_, k, i)) in rows.iter().enumerate() {
                index_npys[k].row(i, &mut buf)?;
                buf[..8].copy_from_slice(&(n as i64).to_le_bytes());
                w.push_bytes(&buf)?;
            }
            w.finish()?;
            let index_npy = (path, rows.len() as u64);
            let schema = tables[0].schema();
            let all = arrow::compute::concat_batches(&schema, &tables)
                .map_err(|e| Error::msg(e.to_string()))?;
            let offsets: Vec<u64> = tables
                .iter()
                .scan(0u64, |acc, t| {
                    let o = *acc;
                    *acc += t.num_rows() as u64;
                    Some(o)
                })
                .collect();
            let take = UInt32Array::from(
                rows.iter()
                    .map(|&(_, k, i)| (offsets[k] + i) as u32)
                    .collect::<Vec<_>>(),
            );
            let mut cols: Vec<ArrayRef> = all
                .columns()
                .iter()
                .map(|c| arrow::compute::take(c.as_ref(), &take, None))
                .collect::<std::result::Result<_, _>>()
                .map_err(|e| Error::msg(e.to_string()))?;
            cols[0] =
                std::sync::Arc::new(Int64Array::from((0..rows.len() as i64).collect::<Vec<_>>()));
            debug_assert_eq!(cols[0].len(), rows.len());
            let batch =
                RecordBatch::try_new(schema, cols).map_err(|e| Error::msg(e.to_string()))?;
            let ipath = sdir.join(format!("{kind}_index.parquet"));
            let index_written = write_table(&ipath, batch)?;
            n_kind.insert(kind, rows.len());
            listed.extend(written);
            listed.push((ipath, index_written.rows));
            listed.push(index_npy);
        }
        // Every frame once, in (episode, frame) order: the single run's rows.
        let mut frames = Vec::new();
        let mut fixes = Vec::new();
        let mut keys: Vec<((i64, i64), usize, u64)> = Vec::new();
        for (k, l) in shards.iter().enumerate() {
            let base = l.shard.dir.join("windows").join(split);
            let t = NpyIn::open(&base.join("frames.npy"))?;
            let ix = NpyIn::open(&base.join("frames_index.npy"))?;
            if let Some(f) = frames.first() {
                t.same_table_as(f)?;
            }
            if ix.rows() != t.rows() || ix.header.descr != "<i8" || ix.row_bytes != 16 {
                return Err(Error::new(
                    &ix.path,
                    "does not match frames.npy (rows or columns): damaged",
                ));
            }
            // Each row a frame of this shard's own pieces of the split.
            let pieces: Vec<(i64, i64, i64)> = l.doc["shard"]["ranges"]
                .as_array()
                .into_iter()
                .flatten()
                .filter(|r| r["split"].as_str() == Some(split.as_str()))
                .filter_map(|r| {
                    Some((
                        r["episode"].as_i64()?,
                        r["first_frame"].as_i64()?,
                        r["last_frame"].as_i64()?,
                    ))
                })
                .collect();
            for i in 0..ix.rows() {
                ix.row(i, &mut buf)?;
                let v = |o: usize| i64::from_le_bytes(buf[o..o + 8].try_into().expect("8 bytes"));
                let (e, f) = (v(0), v(8));
                if !pieces.iter().any(|&(pe, a, b)| pe == e && a <= f && f <= b) {
                    return Err(Error::new(
                        &ix.path,
                        format!("row {i} is frame {f} of episode {e}, which is not among this shard's frames of split {split}: not this shard's index"),
                    ));
                }
                keys.push(((e, f), k, i));
            }
            frames.push(t);
            fixes.push(ix);
        }
        keys.sort();
        if let Some(w) = keys.windows(2).find(|w| w[0].0 == w[1].0) {
            return Err(Error::new(
                &fixes[w[1].1].path,
                format!(
                    "frame {} of episode {} is in two shards",
                    w[0].0 .1, w[0].0 .0
                ),
            ));
        }
        let n_frames = keys.len() as u64;
        for (name, src) in [("frames.npy", &frames), ("frames_index.npy", &fixes)] {
            let mut dims = vec![n_frames];
            dims.extend_from_slice(&src[0].header.shape[1..]);
            let path = sdir.join(name);
            let mut w = NpyWriter::create(&path, &src[0].header.descr, &dims)?;
            for &(_, k, i) in &keys {
                src[k].row(i, &mut buf)?;
                w.push_bytes(&buf)?;
            }
            w.finish()?;
            listed.push((path, n_frames));
        }
        counts.insert(
            split.clone(),
            json!({"labeled": n_kind["labeled"], "unlabeled": n_kind["unlabeled"], "frames": n_frames}),
        );
    }
    // The single run's file order (pipeline/windows.rs): per split the tensors, then the
    // index tables, .npy before .parquet.
    let order = |p: &Path| -> (String, usize) {
        let name = p
            .file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .into_owned();
        let split = p
            .parent()
            .and_then(|d| d.file_name())
            .unwrap_or_default()
            .to_string_lossy()
            .into_owned();
        let pos = [
            "labeled.npy",
            "labeled_labels.npy",
            "unlabeled.npy",
            "frames.npy",
            "frames_index.npy",
            "labeled_index.npy",
            "unlabeled_index.npy",
            "labeled_index.parquet",
            "unlabeled_index.parquet",
        ]
        .iter()
        .position(|n| *n == name)
        .unwrap_or(9);
        (
            splits
                .iter()
                .position(|s| *s == split)
                .map_or(split, |i| format!("{i:04}")),
            pos,
        )
    };
    listed.sort_by_key(|(p, _)| order(p));
    let entries = listed
        .iter()
        .map(|(p, rows)| file_entry(out, p, *rows))
        .collect::<Result<Vec<_>>>()?;
    let mut doc = merged_doc(first, shards, entries);
    doc["counts"] = Value::Object(counts);
    write_json(&dir.join(WINDOWS.manifest), &doc)
}
