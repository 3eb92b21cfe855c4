//! `--to calvin`: `OUT/calvin/{training,validation}/` in CALVIN's own layout, what CALVIN's
//! `DiskDataset` and the codebases built on it read (docs/calvin-out.md).
//!
//! Frames keep their ids and file names. A whole frame is copied as its file is (from a zip,
//! the member inflated once: the npz inside is not opened); with `--keys` a new npz holds the
//! kept members' compressed bytes and CRC-32s as the source stores them, in the source's order:
//! nothing is inflated or compressed again. Side files follow the selection (`--frames
//! annotated`, `--scenes`): episodes become the runs of kept frames inside the source's
//! episodes, `scene_info` keeps the kept scenes, an annotation stays when all its frames do
//! (its inclusive range, as CALVIN's loader reads it, clamped to its episode). A side file the
//! selection leaves as it is is copied byte for byte; a changed one is written as numpy writes
//! it (`pickle::object_npy`).

mod decoded;
pub mod npz;
pub mod pickle;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use rayon::prelude::*;
use serde::Serialize;
use serde_json::json;

use super::output::Output;
use super::{Feed, Sink, Written};
use crate::error::{Error, IoContext, Result};
use crate::model::Scene;
use crate::source::calvin::npz::{frame_file, Key, KEYS};
use crate::source::calvin::pickle::Py;
use crate::source::calvin::{side, side_limit, Tree};
use crate::source::{FrameStore, Split};
use pickle::Val;

/// Which frames `--to calvin` keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Frames {
    /// every frame of every episode
    All,
    /// the frames inside at least one language annotation of --lang-folder
    Annotated,
}

#[derive(Debug, Clone)]
pub struct Options {
    /// The npz members to keep (empty: every member, the frame file copied whole).
    pub keys: Vec<String>,
    pub frames: Frames,
    /// The language folder `--frames annotated` reads.
    pub lang_folder: String,
    /// Scenes to keep (empty: all).
    pub scenes: Vec<Scene>,
    pub allow_empty: bool,
}

/// What one split keeps.
#[derive(Debug, Default, Clone)]
struct Plan {
    /// The new episodes: runs of kept frames inside the source's episodes, by start.
    runs: Vec<(u64, u64)>,
    scenes: BTreeSet<Scene>,
    /// Per language folder, the positions (in its file) of the annotations kept.
    annotations: BTreeMap<String, Vec<usize>>,
}

impl Plan {
    fn frames(&self) -> u64 {
        self.runs.iter().map(|(a, b)| b - a + 1).sum()
    }
}

pub struct CalvinSink {
    pub opts: Options,
    plans: BTreeMap<String, Plan>,
    done: BTreeMap<String, serde_json::Value>,
    /// The source holds decoded values, not npz members (our MCAP or Parquet, a pipe): frames
    /// are written anew from the state vectors (`decoded`).
    decoded: bool,
}

pub const TARGET: &str = "calvin";

impl CalvinSink {
    pub fn new(opts: Options) -> CalvinSink {
        CalvinSink {
            opts,
            plans: BTreeMap::new(),
            done: BTreeMap::new(),
            decoded: false,
        }
    }

    /// The member names to keep from a frame whose members are `present` (in its order).
    fn members<'a>(&self, present: &'a [String]) -> Vec<&'a str> {
        let mut out: Vec<&str> = Vec::new();
        for p in present {
            if (self.opts.keys.is_empty() || self.opts.keys.contains(p)) && !out.contains(&&**p) {
                out.push(p);
            }
        }
        out
    }
}

/// Frames copied per window (the read-ahead of a remote archive: two windows).
const WINDOW: usize = 512;

/// Tell the source that the frames of `win` (sorted) are read next, as runs of consecutive ids.
fn announce(s: &Split, win: &[u64], now: bool) {
    let mut i = 0;
    while i < win.len() {
        let mut j = i;
        while j + 1 < win.len() && win[j + 1] == win[j] + 1 {
            j += 1;
        }
        s.tree.will_need_whole(&s.dir, win[i], win[j], now);
        i = j + 1;
    }
}

/// Merge inclusive ranges (sorted by start) into disjoint ones.
fn union(mut r: Vec<(u64, u64)>) -> Vec<(u64, u64)> {
    r.sort_unstable();
    let mut out: Vec<(u64, u64)> = Vec::new();
    for (a, b) in r {
        match out.last_mut() {
            Some((_, e)) if a <= e.saturating_add(1) => *e = (*e).max(b),
            _ => out.push((a, b)),
        }
    }
    out
}

fn plan(opts: &Options, s: &Split) -> Plan {
    let ann: Vec<(u64, u64)> = match opts.frames {
        Frames::All => Vec::new(),
        Frames::Annotated => union(
            s.lang_folder(&opts.lang_folder)
                .map(|l| {
                    l.annotations
                        .iter()
                        .filter_map(|a| {
                            let ep = &s.episodes[a.episode?];
                            Some((a.start, a.end.min(ep.end)))
                        })
                        .collect()
                })
                .unwrap_or_default(),
        ),
    };
    let mut p = Plan::default();
    for ep in &s.episodes {
        if !opts.scenes.is_empty() && !opts.scenes.contains(&ep.scene) {
            continue;
        }
        let before = p.runs.len();
        match opts.frames {
            Frames::All => p.runs.push((ep.start, ep.end)),
            Frames::Annotated => {
                let lo = ann.partition_point(|&(_, b)| b < ep.start);
                for &(a, b) in ann[lo..].iter().take_while(|&&(a, _)| a <= ep.end) {
                    p.runs.push((a.max(ep.start), b.min(ep.end)));
                }
            }
        }
        if p.runs.len() > before {
            p.scenes.insert(ep.scene);
        }
    }
    // An annotation stays when one run holds all its frames (inclusive, clamped to its episode).
    for l in &s.lang {
        let kept = l
            .annotations
            .iter()
            .filter(|a| {
                let Some(ep) = a.episode.map(|i| &s.episodes[i]) else {
                    return false;
                };
                let last = a.end.min(ep.end);
                let i = p.runs.partition_point(|&(r, _)| r <= a.start);
                i > 0 && p.runs[i - 1].1 >= last
            })
            .map(|a| a.index)
            .collect();
        p.annotations.insert(l.name.clone(), kept);
    }
    p
}

fn letters(scenes: impl IntoIterator<Item = Scene>) -> String {
    scenes
        .into_iter()
        .map(Scene::letter)
        .collect::<Vec<_>>()
        .join(", ")
}

impl Sink for CalvinSink {
    fn target(&self) -> &'static str {
        TARGET
    }

    fn keys(&self) -> Vec<Key> {
        if self.opts.keys.is_empty() {
            return KEYS.to_vec();
        }
        KEYS.iter()
            .filter(|k| self.opts.keys.iter().any(|n| n == k.name))
            .copied()
            .collect()
    }

    fn check(&mut self, splits: &[&Split]) -> Result<()> {
        // Our MCAP and Parquet, and an archive from a pipe, hold the state vectors decoded
        // (exactly), not the npz members: those four are what they can give.
        let decoded = splits.iter().find_map(|s| match (&s.store, &s.tree) {
            (FrameStore::Mcap(_), _) => Some((s, "our MCAP")),
            (FrameStore::Parquet(_), _) => Some((s, "our Parquet")),
            (_, Tree::Stream(_)) => Some((s, "an archive read from a pipe")),
            _ => None,
        });
        if let Some((s, what)) = decoded {
            let state = decoded::state_keys();
            let other: Vec<&String> = self
                .opts
                .keys
                .iter()
                .filter(|k| !state.contains(&k.as_str()))
                .collect();
            if self.opts.keys.is_empty() || !other.is_empty() {
                let asked = if other.is_empty() {
                    "every member".to_string()
                } else {
                    other
                        .iter()
                        .map(|k| k.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                };
                return Err(Error::new(
                    &s.dir,
                    format!(
                        "is {what}, which holds the state vectors only: --to calvin can write from it --keys {} (asked for {asked}; images and depth need CALVIN's npz frames: a folder or a seekable .zip)",
                        state.join(",")
                    ),
                ));
            }
            self.decoded = true;
        }
        let in_data: BTreeSet<Scene> = splits
            .iter()
            .flat_map(|s| s.episodes.iter().map(|e| e.scene))
            .collect();
        let absent: Vec<Scene> = self
            .opts
            .scenes
            .iter()
            .copied()
            .filter(|sc| !in_data.contains(sc))
            .collect();
        if !absent.is_empty() {
            return Err(Error::msg(format!(
                "--scenes: scene {} is not in the data (its scenes: {}; scene D is validation's)",
                letters(absent),
                letters(in_data)
            )));
        }
        if self.opts.frames == Frames::Annotated
            && !splits
                .iter()
                .any(|s| s.lang_folder(&self.opts.lang_folder).is_some())
        {
            return Err(Error::msg(format!(
                "--frames annotated: no split has a {} folder with auto_lang_ann.npy (--lang-folder picks it)",
                self.opts.lang_folder
            )));
        }
        // --keys against the members a frame holds.
        if !self.opts.keys.is_empty() && !self.decoded {
            if let Some((s, f)) = splits
                .iter()
                .find_map(|s| s.present_frames().first().map(|&f| (s, f)))
            {
                let present = s.tree.npz(&s.dir, f)?.keys();
                let unknown: Vec<&String> = self
                    .opts
                    .keys
                    .iter()
                    .filter(|k| !present.contains(k))
                    .collect();
                if !unknown.is_empty() {
                    return Err(Error::msg(format!(
                        "--keys: unknown key {} (the frames hold {})",
                        unknown
                            .iter()
                            .map(|k| k.as_str())
                            .collect::<Vec<_>>()
                            .join(", "),
                        present.join(", ")
                    )));
                }
            }
        }
        for s in splits {
            self.plans.insert(s.name.clone(), plan(&self.opts, s));
        }
        let kept: u64 = self.plans.values().map(Plan::frames).sum();
        if kept == 0 && !self.opts.allow_empty {
            let total: u64 = splits.iter().map(|s| s.frame_count()).sum();
            let mut what = Vec::new();
            if !self.opts.scenes.is_empty() {
                what.push(format!("--scenes {}", letters(self.opts.scenes.clone())));
            }
            if self.opts.frames == Frames::Annotated {
                what.push(format!("--frames annotated ({})", self.opts.lang_folder));
            }
            let names: Vec<&str> = splits.iter().map(|s| s.name.as_str()).collect();
            return Err(Error::msg(format!(
                "the selection keeps no frame: {} selects none of the {total} frames of {} (--allow-empty writes an empty output)",
                if what.is_empty() { "it".to_string() } else { what.join(" with ") },
                names.join(", ")
            )));
        }
        Ok(())
    }

    fn split(&mut self, feed: &dyn Feed, out: &Output) -> Result<Vec<Written>> {
        let s = feed.split();
        let plan = self.plans.get(&s.name).cloned().unwrap_or_default();
        if plan.runs.is_empty() {
            return Ok(Vec::new());
        }
        let dir = out.dir().join(TARGET).join(&s.name);
        crate::fsx::create_dir_all(&dir)?;
        // This run's share: the kept frames inside its pieces (a shard's, or every episode).
        // Side files are the whole split's, the same in every shard (merge takes one copy).
        let pieces = feed.pieces();
        let mine = |f: u64| {
            let i = pieces.partition_point(|p| p.first <= f);
            i > 0 && pieces[i - 1].last >= f
        };
        let frames: Vec<u64> = plan
            .runs
            .iter()
            .flat_map(|&(a, b)| a..=b)
            .filter(|&f| mine(f))
            .collect();
        let bar = feed.bar(frames.len() as u64, "calvin frames");
        let mut all: Vec<Written> = if self.decoded {
            self.decoded_frames(feed, &frames, &dir, &bar)?
        } else {
            // A window of frames at a time, the next one announced while this one is copied: a
            // remote archive (HTTP) fetches them ahead, several requests in flight, instead of
            // one request per frame as it is read.
            let windows: Vec<&[u64]> = frames.chunks(WINDOW).collect();
            let mut all = Vec::with_capacity(frames.len());
            for (k, win) in windows.iter().enumerate() {
                if k == 0 {
                    announce(s, win, true);
                }
                if let Some(next) = windows.get(k + 1) {
                    announce(s, next, false);
                }
                let written: Vec<Vec<Written>> = win
                    .par_chunks(16)
                    .map(|batch| {
                        let mut w = Vec::with_capacity(batch.len());
                        for &f in batch.iter() {
                            w.push(self.frame(s, f, &dir)?);
                            bar.inc(1);
                        }
                        Ok(w)
                    })
                    .collect::<Result<_>>()?;
                all.extend(written.into_iter().flatten());
            }
            all
        };
        bar.finish_and_clear();
        match (&s.store, &s.tree) {
            // A pipe's side files are kept as they arrived: copied or rewritten as from a zip.
            (FrameStore::Npz(_), _) => all.extend(side_files(s, &plan, &dir)?),
            _ => all.extend(decoded::side_files(s, &plan, &dir)?),
        }
        self.done.insert(
            s.name.clone(),
            json!({
                "frames": plan.frames(),
                "episodes": plan.runs.len(),
                "scenes": plan.scenes.iter().map(|s| s.letter()).collect::<Vec<_>>(),
                "annotations": plan.annotations.iter().map(|(k, v)| (k.clone(), json!(v.len()))).collect::<serde_json::Map<_, _>>(),
            }),
        );
        Ok(all)
    }

    fn manifest(&self) -> Option<(&'static str, serde_json::Value)> {
        Some((
            TARGET,
            json!({
                "keys": if self.opts.keys.is_empty() { json!("all") } else { json!(self.opts.keys) },
                "frames": self.opts.frames,
                "lang_folder": self.opts.lang_folder,
                "scenes": if self.opts.scenes.is_empty() { json!("all") } else { json!(self.opts.scenes.iter().map(|s| s.letter()).collect::<Vec<_>>()) },
                "splits": self.done,
            }),
        ))
    }
}

impl CalvinSink {
    /// The `frames` (sorted) of this run from the pipeline's decoded frames, each written anew
    /// from its state vectors.
    fn decoded_frames(
        &self,
        feed: &dyn Feed,
        frames: &[u64],
        dir: &Path,
        bar: &indicatif::ProgressBar,
    ) -> Result<Vec<Written>> {
        let keys = self.keys();
        let mut out = Vec::with_capacity(frames.len());
        feed.rows(
            crate::model::BlockOrder::Raw,
            crate::schema::DiffDirection::Backward,
            &mut |_, chunk, _| {
                let w: Vec<Written> = chunk
                    .par_iter()
                    .filter(|fr| frames.binary_search(&fr.frame).is_ok())
                    .map(|fr| {
                        let dst = frame_file(dir, fr.frame);
                        crate::fsx::write_new(&dst, &decoded::frame_npz(fr, &keys))?;
                        bar.inc(1);
                        Written::of(&dst, 1)
                    })
                    .collect::<Result<_>>()?;
                out.extend(w);
                Ok(())
            },
        )?;
        Ok(out)
    }

    /// One frame file into `dir`: copied whole, or its kept members' stored bytes.
    fn frame(&self, s: &Split, f: u64, dir: &Path) -> Result<Written> {
        let dst = frame_file(dir, f);
        if self.opts.keys.is_empty() {
            match &s.tree {
                Tree::Disk => {
                    crate::cancel::check()?;
                    let src = frame_file(&s.dir, f);
                    let mut from = crate::fsx::open_input(&src).at(&src)?;
                    let mut to = crate::fsx::create_new(&dst)?;
                    std::io::copy(&mut from, &mut to).at(&dst)?;
                }
                tree => crate::fsx::write_new(&dst, &tree.frame_bytes(&s.dir, f)?)?,
            }
        } else {
            let npz = s.tree.npz(&s.dir, f)?;
            let present = npz.keys();
            let names = self.members(&present);
            for k in &self.opts.keys {
                if !names.contains(&k.as_str()) {
                    return Err(Error::new(
                        frame_file(&s.dir, f),
                        format!(
                            "missing member {k}.npy (the frame holds {}); every frame needs the --keys members",
                            present.join(", ")
                        ),
                    ));
                }
            }
            let raw = npz.raw_members(&names)?;
            if !npz::fits(&raw) {
                return Err(Error::new(
                    frame_file(&s.dir, f),
                    "too large for a plain zip",
                ));
            }
            crate::fsx::write_new(&dst, &npz::write(&raw))?;
        }
        Written::of(&dst, 1)
    }
}

/// Copy a file of the source's split as it is.
fn copy_side(s: &Split, rel: &str, dst_dir: &Path) -> Result<Option<Written>> {
    let src = s.dir.join(rel);
    if !s.tree.is_file(&src) {
        return Ok(None);
    }
    let file = Path::new(rel)
        .file_name()
        .and_then(|f| f.to_str())
        .unwrap_or("");
    let bytes = s.tree.read(&src, side_limit(file, s.frame_files.len()))?;
    write_side(&dst_dir.join(rel), &bytes).map(Some)
}

fn write_side(dst: &Path, bytes: &[u8]) -> Result<Written> {
    if let Some(p) = dst.parent() {
        crate::fsx::create_dir_all(p)?;
    }
    crate::fsx::write_new(dst, bytes)?;
    Written::of(dst, 0)
}

fn int_npy(shape: &[u64], values: impl Iterator<Item = u64>) -> Vec<u8> {
    let mut b = crate::sink::npy::header("<i8", shape);
    for v in values {
        b.extend((v as i64).to_le_bytes());
    }
    b
}

/// The split's side files, copied or rewritten for the plan.
fn side_files(s: &Split, plan: &Plan, dir: &Path) -> Result<Vec<Written>> {
    let mut out = Vec::new();
    let mut source: Vec<(u64, u64)> = s.rows.clone();
    source.sort_unstable();
    let same_episodes = source == plan.runs && s.episodes.len() == s.rows.len();
    let copied = |rel: &str, out: &mut Vec<Written>| -> Result<bool> {
        match copy_side(s, rel, dir)? {
            Some(w) => {
                out.push(w);
                Ok(true)
            }
            None => Ok(false),
        }
    };
    if !(same_episodes && copied("ep_start_end_ids.npy", &mut out)?) {
        let n = plan.runs.len() as u64;
        let b = int_npy(&[n, 2], plan.runs.iter().flat_map(|&(a, b)| [a, b]));
        out.push(write_side(&dir.join("ep_start_end_ids.npy"), &b)?);
    }
    if !(same_episodes && copied("ep_lens.npy", &mut out)?) {
        let n = plan.runs.len() as u64;
        let b = int_npy(&[n], plan.runs.iter().map(|&(a, b)| b - a + 1));
        out.push(write_side(&dir.join("ep_lens.npy"), &b)?);
    }
    if let Some(si) = &s.scene_info {
        if si.iter().all(|(sc, _, _)| plan.scenes.contains(sc)) {
            copied("scene_info.npy", &mut out)?;
        } else {
            let path = s.dir.join("scene_info.npy");
            let py = side::object_npy(&path, s.tree.read(&path, 1 << 20)?)?;
            let Py::Dict(kv) = py else {
                return Err(Error::new(&path, "not a dict"));
            };
            let mut keep = Vec::new();
            for (k, v) in &kv {
                let scene = match k {
                    Py::Str(n) => Scene::from_calvin(n),
                    _ => None,
                };
                if scene.is_some_and(|sc| plan.scenes.contains(&sc)) {
                    keep.push((val(&path, k)?, val(&path, v)?));
                }
            }
            let b = pickle::object_npy(&Val::Dict(keep));
            out.push(write_side(&dir.join("scene_info.npy"), &b)?);
        }
    }
    for l in &s.lang {
        let rel = format!("{}/auto_lang_ann.npy", l.name);
        let path = s.dir.join(&rel);
        let bytes = s
            .tree
            .read(&path, side_limit("auto_lang_ann.npy", s.frame_files.len()))?;
        let kept = plan.annotations.get(&l.name).cloned().unwrap_or_default();
        let py = side::object_npy(&path, bytes.clone())?;
        let n = match py.get("info").and_then(|i| i.get("indx")) {
            Some(Py::List(v)) => v.len(),
            _ => return Err(Error::new(&path, "no info.indx list")),
        };
        if kept.len() == n {
            out.push(write_side(&dir.join(&rel), &bytes)?);
        } else {
            let v = lang_subset(&path, &py, n, &kept)?;
            out.push(write_side(&dir.join(&rel), &pickle::object_npy(&v))?);
        }
        if let Some(w) = copy_side(s, &format!("{}/embeddings.npy", l.name), dir)? {
            out.push(w);
        }
    }
    if let Some(w) = copy_side(s, "statistics.yaml", dir)? {
        out.push(w);
    }
    out.extend(copy_tree(s, ".hydra", dir)?);
    Ok(out)
}

/// Every file below `rel` (a folder of the split), copied.
fn copy_tree(s: &Split, rel: &str, dir: &Path) -> Result<Vec<Written>> {
    let src = s.dir.join(rel);
    if !s.tree.is_dir(&src) {
        return Ok(Vec::new());
    }
    let (_, mut entries) = s.tree.listing(&src)?;
    let mut out = Vec::new();
    entries.sort();
    for (name, is_dir) in entries {
        let sub = format!("{rel}/{name}");
        if is_dir {
            out.extend(copy_tree(s, &sub, dir)?);
        } else if s.tree.special_file(&s.dir.join(&sub)).is_none() {
            let bytes = s.tree.read(&s.dir.join(&sub), 64 << 20)?;
            out.push(write_side(&dir.join(&sub), &bytes)?);
        }
    }
    Ok(out)
}

/// A value read from a source pickle, to write again.
fn val(path: &Path, p: &Py) -> Result<Val> {
    Ok(match p {
        Py::None => Val::None,
        Py::Bool(b) => Val::Bool(*b),
        Py::Int(i) => Val::Int(*i),
        Py::Float(f) => Val::Float(*f),
        Py::Str(s) => Val::Str(s.clone()),
        Py::List(v) => Val::List(v.iter().map(|x| val(path, x)).collect::<Result<_>>()?),
        Py::Dict(kv) => Val::Dict(
            kv.iter()
                .map(|(k, v)| Ok((val(path, k)?, val(path, v)?)))
                .collect::<Result<_>>()?,
        ),
        Py::Array(a) if a.descr != "|O" && !a.fortran_order => Val::Array {
            descr: a.descr.clone(),
            shape: a.shape.clone(),
            data: a.data.clone(),
        },
        other => {
            return Err(Error::new(
                path,
                format!(
                    "holds a {}, which --to calvin cannot write again (only dicts, lists, strings, numbers and numeric arrays)",
                    other.kind()
                ),
            ))
        }
    })
}

/// `auto_lang_ann`'s dict with only the `kept` annotations: every list (and array row) of the
/// `language` and `info` dicts that has one entry per annotation is cut to the kept ones;
/// `info.indx` pairs are written as CALVIN's annotator writes them, tuples of numpy int64.
fn lang_subset(path: &Path, py: &Py, n: usize, kept: &[usize]) -> Result<Val> {
    let Py::Dict(top) = py else {
        return Err(Error::new(path, "not a dict"));
    };
    let mut out = Vec::new();
    for (k, v) in top {
        let inner = match (k, v) {
            (Py::Str(name), Py::Dict(kv)) if name == "language" || name == "info" => {
                let mut d = Vec::new();
                for (k2, v2) in kv {
                    let is_indx = name == "info" && matches!(k2, Py::Str(x) if x == "indx");
                    let cut = match v2 {
                        Py::List(items) if items.len() == n => {
                            let items = kept
                                .iter()
                                .map(|&i| match (&items[i], is_indx) {
                                    (Py::List(pair), true) => Ok(Val::Tuple(
                                        pair.iter()
                                            .map(|x| match x {
                                                Py::Int(i) => Ok(Val::I64(*i)),
                                                o => val(path, o),
                                            })
                                            .collect::<Result<_>>()?,
                                    )),
                                    (x, _) => val(path, x),
                                })
                                .collect::<Result<_>>()?;
                            Val::List(items)
                        }
                        Py::Array(a)
                            if a.descr != "|O" && a.shape.first() == Some(&(n as u64)) && n > 0 =>
                        {
                            let row = a.data.len() / n;
                            let mut data = Vec::with_capacity(row * kept.len());
                            for &i in kept {
                                data.extend(&a.data[i * row..(i + 1) * row]);
                            }
                            let mut shape = a.shape.clone();
                            shape[0] = kept.len() as u64;
                            Val::Array {
                                descr: a.descr.clone(),
                                shape,
                                data,
                            }
                        }
                        other => val(path, other)?,
                    };
                    d.push((val(path, k2)?, cut));
                }
                Val::Dict(d)
            }
            (_, other) => val(path, other)?,
        };
        out.push((val(path, k)?, inner));
    }
    Ok(Val::Dict(out))
}
