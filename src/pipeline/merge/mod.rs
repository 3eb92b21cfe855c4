//! Shards back into one output: exactly the tree a single run writes.
//!
//! Everything is checked before anything is written: the shards of each kind (convert, windows,
//! stats) must come from the same run (source, frames and every output option equal), be all
//! there (indices 0..N-1, each once), complete (their manifest present, every file it lists
//! there with the recorded size) and cut at the same boundaries. Then each kind is one output
//! transaction into OUT: data files are hard-linked from the shards (copied across file
//! systems), so the shards stay intact whatever happens; windows are re-ordered into the single
//! run's order and numbered again; stats are recomputed from the exact partials and the values.
//!
//! Here: finding and loading the shards and checking what they must share; `convert`,
//! `windows` and `stats` merge each kind.

mod convert;
mod stats;
mod windows;

use std::path::{Path, PathBuf};

use serde_json::{json, Value};

use super::shard::{dir_name, parse_dir_name};
use super::{CONVERT, STATS, WINDOWS};
use crate::error::{Error, IoContext, Result};
use crate::sink::output::{Output, Spec};
use crate::source::ReadOptions;
use convert::merge_convert;
use stats::merge_stats;
use windows::merge_windows;

pub use windows::read_shard_npy;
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
pub(super) enum Kind {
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
pub(super) struct Loaded {
    shard: ShardDir,
    doc: Value,
}

pub(super) fn read_json(p: &Path) -> Result<Value> {
    let text = crate::fsx::read_input_text(p).at(p)?;
    serde_json::from_str(&text).map_err(|e| Error::new(p, format!("not valid JSON: {e}")))
}

/// The manifest's file list as `(path, bytes, xxh3)`.
pub(super) fn files(doc: &Value) -> Vec<(String, Option<u64>, Option<String>)> {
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
pub(super) fn first_difference(a: &Value, b: &Value) -> String {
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
pub(super) fn load(kind: Kind, shards: &[ShardDir], read: &ReadOptions) -> Result<Vec<Loaded>> {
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
    check_source(kind, &out, read)?;
    Ok(out)
}

/// Every shard read the source as it is now: each shard's fingerprint of its own frames and the
/// side files, computed again here. A source changed between array tasks (or after them) is
/// refused; one no longer at its path cannot be checked, and the merge says so.
pub(super) fn check_source(kind: Kind, shards: &[Loaded], read: &ReadOptions) -> Result<()> {
    let Some(first) = shards.first() else {
        return Ok(());
    };
    let Some(src) = first.doc["shard"]["run"]["source"].as_str() else {
        return Ok(());
    };
    let ds = match crate::source::Dataset::open_lenient(Path::new(src), read) {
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

pub(super) fn file_entry(out: &Output, path: &Path, rows: u64) -> Result<Value> {
    let bytes = std::fs::metadata(path).at(path)?.len();
    Ok(json!({"path": out.rel(path), "rows": rows, "bytes": bytes}))
}

/// The merged manifest: shard 0's without its shard record, with the merged files.
pub(super) fn merged_doc(first: &Value, shards: &[Loaded], files: Vec<Value>) -> Value {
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
pub(super) fn one_copy(shards: &[Loaded], rel: &str, out: &Output, rows: u64) -> Result<Value> {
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

/// Merge every kind of output the shards hold into `out`, reading their source again with
/// `read` (to check it). Returns the kinds merged.
pub fn merge(
    inputs: &[PathBuf],
    out: &Path,
    force: bool,
    read: &ReadOptions,
) -> Result<Vec<&'static str>> {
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
        .map(|&k| load(k, &shards, read).map(|l| (k, l)))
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
