//! Shards back into one output: exactly the tree a single run writes.
//!
//! Everything is checked before anything is written: the shards of each kind (convert, windows,
//! stats) must come from the same run (source, frames and every output option equal), be all
//! there (indices 0..N-1, each once), complete (their manifest present, every file it lists
//! there with the recorded size) and cut at the same boundaries. Then each kind is one output
//! transaction into OUT: data files are hard-linked from the shards (copied across file
//! systems), so the shards stay intact whatever happens; windows are re-ordered into the single
//! run's order and numbered again; stats are recomputed from the exact partials and the values.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Read;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use arrow::array::{Array, ArrayRef, Int64Array, RecordBatch, UInt32Array};
use serde_json::{json, Value};

use super::shard::{dir_name, parse_dir_name};
use super::{CONVERT, STATS, STATS_VALUES, WINDOWS};
use crate::derive::stats::{self, Column, Meta, Partial};
use crate::derive::windows::INDEX_COLUMNS;
use crate::error::{Error, IoContext, Result};
use crate::sink::npy::NpyWriter;
use crate::sink::output::{Output, Spec};
use crate::sink::parquet::write_table;
use crate::sink::{write_json, write_text};
use crate::source::calvin::npy;

/// One shard folder found on the command line.
#[derive(Debug, Clone)]
pub struct ShardDir {
    pub index: usize,
    pub count: usize,
    pub dir: PathBuf,
}

/// The shard folders named (each a `shard-IIII-of-NNNN`, or a folder holding them), sorted,
/// all there and each once.
pub fn find(inputs: &[PathBuf]) -> Result<Vec<ShardDir>> {
    let mut found: Vec<ShardDir> = Vec::new();
    for p in inputs {
        if std::fs::symlink_metadata(p).is_err() {
            return Err(Error::new(p, "does not exist"));
        }
        let name = p.file_name().map(|n| n.to_string_lossy().into_owned());
        if let Some((index, count)) = name.as_deref().and_then(parse_dir_name) {
            if !p.is_dir() {
                return Err(Error::new(p, "is not a folder"));
            }
            found.push(ShardDir {
                index,
                count,
                dir: p.clone(),
            });
            continue;
        }
        if !p.is_dir() {
            return Err(Error::new(
                p,
                "is neither a shard folder (shard-IIII-of-NNNN) nor a folder holding them",
            ));
        }
        let before = found.len();
        let mut entries: Vec<_> = std::fs::read_dir(p).at(p)?.flatten().collect();
        entries.sort_by_key(|e| e.file_name());
        for e in entries {
            let n = e.file_name().to_string_lossy().into_owned();
            if let Some((index, count)) = parse_dir_name(&n) {
                if e.path().is_dir() {
                    found.push(ShardDir {
                        index,
                        count,
                        dir: e.path(),
                    });
                }
            }
        }
        if found.len() == before {
            return Err(Error::new(
                p,
                "holds no shard folders (shard-IIII-of-NNNN): run convert/windows/stats with --num-shards first",
            ));
        }
    }
    let count = found[0].count;
    if let Some(other) = found.iter().find(|s| s.count != count) {
        return Err(Error::new(
            &other.dir,
            format!(
                "is a shard of {} shards, but {} is one of {count}: shards of different runs",
                other.count,
                found[0].dir.display()
            ),
        ));
    }
    found.sort_by_key(|s| s.index);
    for w in found.windows(2) {
        if w[0].index == w[1].index {
            return Err(Error::new(
                &w[1].dir,
                format!(
                    "is shard {} of {count} a second time (also {}): give each shard once",
                    w[0].index,
                    w[0].dir.display()
                ),
            ));
        }
    }
    let missing: Vec<usize> = (0..count)
        .filter(|i| !found.iter().any(|s| s.index == *i))
        .collect();
    if let Some(&m) = missing.first() {
        let parent = found[0].dir.parent().unwrap_or(Path::new("."));
        return Err(Error::new(
            parent.join(dir_name(m, count)),
            format!(
                "missing: {} of {count} shards are not there (indices {missing:?}); rerun those array tasks",
                missing.len()
            ),
        ));
    }
    Ok(found)
}

/// What a command leaves in a shard folder, and how it is merged.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Convert,
    Windows,
    Stats,
}

impl Kind {
    const ALL: [Kind; 3] = [Kind::Convert, Kind::Windows, Kind::Stats];
    fn spec(self) -> Spec {
        match self {
            Kind::Convert => CONVERT,
            Kind::Windows => WINDOWS,
            Kind::Stats => STATS,
        }
    }
    fn name(self) -> &'static str {
        match self {
            Kind::Convert => "convert",
            Kind::Windows => "windows",
            Kind::Stats => "stats",
        }
    }
}

/// One shard's manifest of one kind, checked.
struct Loaded {
    shard: ShardDir,
    doc: Value,
}

fn read_json(p: &Path) -> Result<Value> {
    let text = crate::fsx::read_input_text(p).at(p)?;
    serde_json::from_str(&text).map_err(|e| Error::new(p, format!("not valid JSON: {e}")))
}

/// The manifest's file list as `(path, bytes, xxh3)`.
fn files(doc: &Value) -> Vec<(String, Option<u64>, Option<String>)> {
    doc["files"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|f| match f {
            Value::String(s) => Some((s.clone(), None, None)),
            _ => Some((
                f["path"].as_str()?.to_string(),
                f["bytes"].as_u64(),
                f["xxh3"].as_str().map(str::to_string),
            )),
        })
        .collect()
}

/// The first key where two run descriptions differ (for the error message).
fn first_difference(a: &Value, b: &Value) -> String {
    match (a.as_object(), b.as_object()) {
        (Some(x), Some(y)) => x
            .iter()
            .find(|(k, v)| y.get(*k) != Some(*v))
            .map(|(k, v)| {
                format!(
                    "{k} is {} here, {} in shard 0",
                    y.get(k).unwrap_or(&Value::Null),
                    v
                )
            })
            .unwrap_or_else(|| "their keys differ".into()),
        _ => "their descriptions differ".into(),
    }
}

/// Load and check the shards of one kind: complete, same run, same cuts, contiguous.
fn load(kind: Kind, shards: &[ShardDir]) -> Result<Vec<Loaded>> {
    let manifest = kind.spec().manifest;
    let mut out: Vec<Loaded> = Vec::new();
    for s in shards {
        let p = s.dir.join(manifest);
        if !p.is_file() {
            return Err(Error::new(
                &s.dir,
                format!(
                    "incomplete: no {manifest} (its {} run did not finish); rerun that shard",
                    kind.name()
                ),
            ));
        }
        let doc = read_json(&p)?;
        let sh = &doc["shard"];
        if sh.is_null() {
            return Err(Error::new(&p, "is not a shard's manifest (it has no \"shard\" record): a single run's output needs no merge"));
        }
        if sh["index"].as_u64() != Some(s.index as u64)
            || sh["count"].as_u64() != Some(s.count as u64)
        {
            return Err(Error::new(
                &p,
                format!(
                    "describes shard {} of {}, but its folder is {}: a folder renamed by hand?",
                    sh["index"],
                    sh["count"],
                    dir_name(s.index, s.count)
                ),
            ));
        }
        let listed = files(&doc);
        // Every file a shard writes is listed: its manifest (`manifest.json` lists itself) and
        // a hash for each data file, so that a dropped entry or an edited byte is refused.
        let names: std::collections::BTreeSet<&str> =
            listed.iter().map(|(r, ..)| r.as_str()).collect();
        let mut present = Vec::new();
        for name in kind.spec().owns {
            present.extend(crate::sink::output::files_below(&s.dir, &s.dir.join(name))?);
        }
        for f in present {
            let hidden = Path::new(&f)
                .components()
                .any(|c| c.as_os_str().to_string_lossy().starts_with('.'));
            if !hidden && f != manifest && !names.contains(f.as_str()) {
                return Err(Error::new(
                    s.dir.join(&f),
                    format!("is in the shard but its {manifest} does not list it (an entry dropped by hand, or a file of the wrong run): refusing to merge an output that would lack it; rerun that shard with --force"),
                ));
            }
        }
        for (rel, bytes, hash) in &listed {
            if Path::new(rel)
                .components()
                .any(|c| !matches!(c, std::path::Component::Normal(_)))
            {
                return Err(Error::new(
                    &p,
                    format!("lists {rel:?}, which is not a path inside the shard"),
                ));
            }
            if rel != manifest && hash.is_none() {
                return Err(Error::new(&p, format!("has no content hash (xxh3) for {rel}: made by an older calvin-tool, or edited; rerun that shard with --force")));
            }
            let _ = bytes;
        }
        let hashes: Vec<Result<()>> = {
            use rayon::prelude::*;
            listed
                .par_iter()
                .filter(|(rel, ..)| rel != manifest)
                .map(|(rel, _, hash)| {
                    let f = s.dir.join(rel);
                    if crate::fsx::regular_file_in(&s.dir, Path::new(rel)).is_err() {
                        // Refused below, with the reason.
                        return Ok(());
                    }
                    let got = crate::sink::output::content_hash(&f)?;
                    match hash {
                        Some(h) if *h != got => Err(Error::new(&f, format!("its content differs from what its shard recorded (xxh3 {got}, manifest says {h}): the shard was changed or damaged after it was written; rerun it with --force"))),
                        _ => Ok(()),
                    }
                })
                .collect()
        };
        for (rel, bytes, _) in listed {
            let f = s.dir.join(&rel);
            if std::fs::symlink_metadata(&f).is_err() {
                return Err(Error::new(
                    &f,
                    format!(
                        "is listed by {} but missing: the shard is damaged; rerun it with --force",
                        p.display()
                    ),
                ));
            }
            // No symlink and no special file anywhere on the way (docs/reliability.md).
            let md = crate::fsx::regular_file_in(&s.dir, Path::new(&rel))?;
            if let Some(b) = bytes {
                if md.len() != b {
                    return Err(Error::new(&f, format!("has {} bytes, its manifest says {b}: the shard is damaged; rerun it with --force", md.len())));
                }
            }
        }
        hashes.into_iter().collect::<Result<Vec<()>>>()?;
        if let Some(first) = out.first() {
            let (a, b) = (&first.doc["shard"], sh);
            if a["run"] != b["run"] {
                return Err(Error::new(
                    &s.dir,
                    format!("comes from another run than {} ({}): shards of one merge must share source and options", first.shard.dir.display(), first_difference(&a["run"], &b["run"])),
                ));
            }
            if a["bounds"] != b["bounds"] {
                return Err(Error::new(
                    &s.dir,
                    format!(
                        "was cut at other frame boundaries than {}",
                        first.shard.dir.display()
                    ),
                ));
            }
        }
        let bounds = sh["bounds"].as_array().cloned().unwrap_or_default();
        let pos = &sh["positions"];
        if bounds.len() != s.count + 1 || pos[0] != bounds[s.index] || pos[1] != bounds[s.index + 1]
        {
            return Err(Error::new(
                &p,
                "its frame range does not match its shard boundaries",
            ));
        }
        out.push(Loaded {
            shard: s.clone(),
            doc,
        });
    }
    check_source(kind, &out)?;
    Ok(out)
}

/// Every shard read the source as it is now: each shard's fingerprint of its own frames and the
/// side files, computed again here. A source changed between array tasks (or after them) is
/// refused; one no longer at its path cannot be checked, and the merge says so.
fn check_source(kind: Kind, shards: &[Loaded]) -> Result<()> {
    let Some(first) = shards.first() else {
        return Ok(());
    };
    let Some(src) = first.doc["shard"]["run"]["source"].as_str() else {
        return Ok(());
    };
    let ds = match crate::source::Dataset::open_lenient(Path::new(src)) {
        Ok(ds) => ds,
        Err(_) => {
            crate::note!(
                "warning: the {} shards' source {src} cannot be opened here: not checked against what the shards read",
                kind.name()
            );
            return Ok(());
        }
    };
    for l in shards {
        let sh = &l.doc["shard"];
        let Some(fps) = sh["fingerprints"].as_object() else {
            return Err(Error::new(&l.shard.dir, "its manifest has no source fingerprints: made by an older calvin-tool; rerun that shard with --force"));
        };
        for (split, want) in fps {
            let ranges: Vec<(u64, u64)> = sh["ranges"]
                .as_array()
                .into_iter()
                .flatten()
                .filter(|r| r["split"].as_str() == Some(split))
                .filter_map(|r| Some((r["first_frame"].as_u64()?, r["last_frame"].as_u64()?)))
                .collect();
            let now = ds.split(split).map(|s| s.fingerprint(&ranges));
            if now.as_deref() != want.as_str() {
                return Err(Error::new(
                    &l.shard.dir,
                    format!("read split {split} of {src} as it no longer is (source fingerprint {} then, {} now): the source changed between or after the array tasks; rerun the shards whose frames or side files changed, with --force", want.as_str().unwrap_or("?"), now.as_deref().unwrap_or("missing")),
                ));
            }
        }
    }
    Ok(())
}

use crate::fsx::link_or_copy;

fn file_entry(out: &Output, path: &Path, rows: u64) -> Result<Value> {
    let bytes = std::fs::metadata(path).at(path)?.len();
    Ok(json!({"path": out.rel(path), "rows": rows, "bytes": bytes}))
}

/// The merged manifest: shard 0's without its shard record, with the merged files.
fn merged_doc(first: &Value, shards: &[Loaded], files: Vec<Value>) -> Value {
    let mut doc = first.clone();
    if let Some(m) = doc.as_object_mut() {
        m.remove("shard");
    }
    doc["files"] = Value::Array(files);
    doc["merged_from"] = json!({
        "shards": shards.len(),
        "folders": shards.iter().map(|s| s.shard.dir.display().to_string()).collect::<Vec<_>>(),
    });
    doc
}

/// A file every shard wrote alike (a dataset-wide table, a side file): checked equal in every
/// shard, then one copy into OUT; its manifest entry.
fn one_copy(shards: &[Loaded], rel: &str, out: &Output, rows: u64) -> Result<Value> {
    let src = shards[0].shard.dir.join(rel);
    let want = std::fs::read(&src).at(&src)?;
    for l in &shards[1..] {
        let p = l.shard.dir.join(rel);
        if std::fs::read(&p).at(&p)? != want {
            return Err(Error::new(
                &p,
                format!(
                    "differs from {}: the shards saw different side files",
                    src.display()
                ),
            ));
        }
    }
    let dst = out.dir().join(rel);
    link_or_copy(&src, &dst)?;
    file_entry(out, &dst, rows)
}

fn merge_convert(shards: &[Loaded], out: &Output) -> Result<()> {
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

/// A shard's `.npy`: its header and an open file to read rows from.
struct NpyIn {
    path: PathBuf,
    file: File,
    header: npy::Header,
    row_bytes: u64,
}

impl NpyIn {
    fn open(path: &Path) -> Result<NpyIn> {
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
    fn same_table_as(&self, first: &NpyIn) -> Result<()> {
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

    fn rows(&self) -> u64 {
        self.header.shape.first().copied().unwrap_or(0)
    }

    fn read_at(&self, offset: u64, buf: &mut [u8]) -> Result<()> {
        self.file
            .read_exact_at(buf, self.header.data_offset as u64 + offset)
            .at(&self.path)
    }

    fn row(&self, i: u64, buf: &mut Vec<u8>) -> Result<()> {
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

fn index_batch(path: &Path) -> Result<RecordBatch> {
    let batches = crate::source::parquet::read_all(path)?;
    let schema = crate::source::parquet::read_schema(path)?;
    arrow::compute::concat_batches(&schema, &batches).map_err(|e| Error::new(path, e.to_string()))
}

fn merge_windows(shards: &[Loaded], out: &Output) -> Result<()> {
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

fn merge_stats(shards: &[Loaded], out: &Output) -> Result<()> {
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

/// Merge every kind of output the shards hold into `out`. Returns the kinds merged.
pub fn merge(inputs: &[PathBuf], out: &Path, force: bool) -> Result<Vec<&'static str>> {
    let shards = find(inputs)?;
    // A merge into one of its own shards would link files onto themselves.
    if let Ok(o) = out.canonicalize() {
        if let Some(s) = shards
            .iter()
            .find(|s| s.dir.canonicalize().is_ok_and(|d| o.starts_with(&d)))
        {
            return Err(Error::new(
                &s.dir,
                "is the merge's own --out: choose another folder",
            ));
        }
    }
    let present: Vec<Kind> = Kind::ALL
        .into_iter()
        .filter(|k| {
            shards
                .iter()
                .any(|s| s.dir.join(k.spec().manifest).is_file())
        })
        .collect();
    if present.is_empty() {
        return Err(Error::new(
            &shards[0].dir,
            "incomplete: no shard holds a finished convert, windows or stats output; rerun the array",
        ));
    }
    // Every check of every kind before the first byte is written.
    let loaded: Vec<(Kind, Vec<Loaded>)> = present
        .iter()
        .map(|&k| load(k, &shards).map(|l| (k, l)))
        .collect::<Result<_>>()?;
    // One transaction for all kinds: a failed or interrupted merge leaves OUT as it was.
    let specs: Vec<Spec> = present.iter().map(|k| k.spec()).collect();
    let o = Output::begin_all(out, &specs, force)?;
    for (k, l) in &loaded {
        match k {
            Kind::Convert => merge_convert(l, &o)?,
            Kind::Windows => merge_windows(l, &o)?,
            Kind::Stats => merge_stats(l, &o)?,
        }
    }
    o.commit()?;
    Ok(present.iter().map(|k| k.name()).collect())
}
