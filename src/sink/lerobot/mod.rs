//! A CALVIN split as a LeRobot v3.0 dataset (`convert --to lerobot`, docs/lerobot.md).
//!
//! LeRobot's own code is the spec (`src/lerobot/datasets/` of huggingface/lerobot): `meta/info.json`,
//! `meta/stats.json`, `meta/tasks.parquet` (a pandas frame indexed by the task text),
//! `meta/episodes/chunk-XXX/file-XXX.parquet`, `data/chunk-XXX/file-XXX.parquet` and, with cameras,
//! `videos/<key>/chunk-XXX/file-XXX.mp4`. Episodes are written in order, frames read in parallel by
//! a reader thread while this one writes; files roll between episodes at the size limits, as
//! LeRobot's writer rolls them. With videos, episodes are encoded in segments, several at once
//! (`segments`); a shard writes its share of the episodes numbered as in the whole dataset, and
//! `merge` joins the shards into the single run's dataset.

pub mod depth;
pub mod episodes;
pub mod merge;
pub mod segments;
pub mod stats;
mod tables;
pub mod video;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{ArrayRef, FixedSizeListArray, Float32Array, Int64Array, RecordBatch};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use rayon::prelude::*;
use serde_json::{json, Value};

use crate::error::{Error, Result};
use crate::model::Shard;
use crate::model::{BlockOrder, Frame};
use crate::schema;
use crate::sink::parquet::TableWriter;
use crate::sink::{write_json, Written};
use crate::source::calvin::npz::{self, Key};
use crate::source::{FrameStore, Split};
use episodes::{Layout, Plan, TaskText};
use video::VideoOptions;

pub const CODEBASE_VERSION: &str = "v3.0";

/// `--lerobot-version`: the layout LeRobot reads. v3.0 (lerobot 0.4 and later) keeps many episodes
/// per file; v2.1 (lerobot 0.3.3, what openpi and GR00T pipelines load) one file per episode.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
pub enum Version {
    #[value(name = "3.0")]
    #[serde(rename = "v3.0")]
    V30,
    #[value(name = "2.1")]
    #[serde(rename = "v2.1")]
    V21,
}

impl Version {
    pub fn codebase(self) -> &'static str {
        match self {
            Version::V30 => "v3.0",
            Version::V21 => "v2.1",
        }
    }
}

/// v2.1's paths (lerobot 0.3.3 `DEFAULT_PARQUET_PATH`, `DEFAULT_VIDEO_PATH`).
const V21_DATA: &str = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet";
const V21_VIDEO: &str =
    "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4";

/// v2.1's file of episode `e` below `root`: `data/chunk-CCC/episode_EEEEEE.parquet`, or a
/// camera's `videos/chunk-CCC/<key>/episode_EEEEEE.mp4`.
pub fn v21_path(root: &Path, e: usize, chunks_size: u64, video_key: Option<&str>) -> PathBuf {
    let chunk = format!("chunk-{:03}", e as u64 / chunks_size.max(1));
    match video_key {
        None => root
            .join("data")
            .join(chunk)
            .join(format!("episode_{e:06}.parquet")),
        Some(k) => root
            .join("videos")
            .join(chunk)
            .join(k)
            .join(format!("episode_{e:06}.mp4")),
    }
}
pub const FPS: u32 = 30;
pub const ROBOT_TYPE: &str = "franka";
const CHUNK_FILE: &str = "chunk-{chunk_index:03d}/file-{file_index:03d}";

/// `--lerobot-action`
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Action {
    /// CALVIN's rel_actions (scaled, clipped relative TCP motion + gripper)
    Relative,
    /// CALVIN's actions (absolute target TCP pose + gripper)
    Absolute,
}

#[derive(Debug, Clone)]
pub struct Options {
    pub layout: Layout,
    pub task_text: TaskText,
    pub action: Action,
    /// None: a state-only dataset.
    pub video: Option<VideoOptions>,
    pub lang_folder: String,
    pub chunks_size: u64,
    /// MB (2^20 bytes); fractions allowed (tests roll files on small data).
    pub data_files_size_in_mb: f64,
    pub video_files_size_in_mb: f64,
    /// Video segments hold at least this many frames (docs/lerobot.md).
    pub segment_frames: u64,
    /// Segments encoded at once (each by one ffmpeg per camera).
    pub jobs: usize,
    pub version: Version,
    /// The depth cameras too (`--depth`, docs/lerobot.md).
    pub depth: bool,
    pub source: String,
}

/// The video features: the two RGB cameras, then (`--depth`) the two depth cameras.
pub const VIDEOS: [(&str, Key); 4] = [
    ("observation.images.static", npz::RGB_STATIC),
    ("observation.images.gripper", npz::RGB_GRIPPER),
    ("observation.images.depth_static", npz::DEPTH_STATIC),
    ("observation.images.depth_gripper", npz::DEPTH_GRIPPER),
];

/// The RGB cameras (what tests and callers without depth name).
pub const CAMERAS: [(&str, Key); 2] = [VIDEOS[0], VIDEOS[1]];

/// The video features of a dataset with or without depth.
pub fn cameras(depth: bool) -> &'static [(&'static str, Key)] {
    &VIDEOS[..if depth { 4 } else { 2 }]
}

/// Whether video feature `i` (into [`VIDEOS`]) is a depth camera.
pub fn is_depth(i: usize) -> bool {
    i >= 2
}

/// What a feature holds.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    /// float32 vector of this width
    Vector(usize),
    /// int64 or float32 scalar
    Int,
    Float,
    /// video feature index into [`VIDEOS`]
    Video(usize),
}

struct Feature {
    name: &'static str,
    kind: Kind,
    names: Option<Vec<String>>,
}

/// Every feature of the dataset in info.json's order: the one list the data columns, the stats
/// and info.json are made from.
fn features(o: &Options) -> Vec<Feature> {
    features_of(o.action, o.video.is_some(), o.depth)
}

fn features_of(action: Action, video: bool, depth: bool) -> Vec<Feature> {
    let names = |v: Vec<schema::Field>| Some(v.into_iter().map(|f| f.name).collect());
    let action = match action {
        Action::Relative => schema::rel_action(),
        Action::Absolute => schema::action(),
    };
    let mut v = vec![
        Feature {
            name: "observation.state",
            kind: Kind::Vector(15),
            names: names(schema::ro()),
        },
        Feature {
            name: "observation.environment_state",
            kind: Kind::Vector(24),
            names: names(schema::so(BlockOrder::Colour)),
        },
        Feature {
            name: "action",
            kind: Kind::Vector(7),
            names: names(action),
        },
    ];
    if video {
        for (i, (name, _)) in cameras(depth).iter().enumerate() {
            v.push(Feature {
                name,
                kind: Kind::Video(i),
                names: Some(["height", "width", "channels"].map(String::from).to_vec()),
            });
        }
    }
    v.push(Feature {
        name: "timestamp",
        kind: Kind::Float,
        names: None,
    });
    for name in [
        "frame_index",
        "episode_index",
        "index",
        "task_index",
        "calvin_frame",
    ] {
        v.push(Feature {
            name,
            kind: Kind::Int,
            names: None,
        });
    }
    v
}

fn item(dt: DataType) -> Arc<Field> {
    Arc::new(Field::new("item", dt, true))
}

fn data_schema(feats: &[Feature]) -> SchemaRef {
    let fields: Vec<Field> = feats
        .iter()
        .filter_map(|f| match f.kind {
            Kind::Vector(n) => Some(Field::new(
                f.name,
                DataType::FixedSizeList(item(DataType::Float32), n as i32),
                true,
            )),
            Kind::Float => Some(Field::new(f.name, DataType::Float32, true)),
            Kind::Int => Some(Field::new(f.name, DataType::Int64, true)),
            Kind::Video(_) => None,
        })
        .collect();
    Arc::new(Schema::new(fields))
}

/// A frame's values of the non-video features, in feature order (floats as stored: f32).
fn frame_values(o: &Options, fr: &Frame, scene: crate::model::Scene) -> [Vec<f32>; 3] {
    let state = fr.robot_obs.map(|x| x as f32).to_vec();
    let env = fr.so(scene, BlockOrder::Colour).map(|x| x as f32).to_vec();
    let act = match o.action {
        Action::Relative => fr.rel_actions,
        Action::Absolute => fr.actions,
    }
    .map(|x| x as f32)
    .to_vec();
    [state, env, act]
}

/// `(chunk, file)` of a rolled file series.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct At {
    chunk: u64,
    file: u64,
}

impl At {
    fn next(self, chunks_size: u64) -> At {
        if self.file + 1 >= chunks_size {
            At {
                chunk: self.chunk + 1,
                file: 0,
            }
        } else {
            At {
                chunk: self.chunk,
                file: self.file + 1,
            }
        }
    }

    fn path(self, base: &Path, ext: &str) -> PathBuf {
        base.join(format!("chunk-{:03}", self.chunk))
            .join(format!("file-{:03}.{ext}", self.file))
    }
}

/// The file number `n` of a rolled series as `(chunk, file)`.
fn nth(n: u64, chunks_size: u64) -> At {
    At {
        chunk: n / chunks_size.max(1),
        file: n % chunks_size.max(1),
    }
}

/// The data file of every episode: a file rolls before the episode that would take it past
/// `max_rows` (LeRobot's rule), so it depends on the episode lengths alone and a shard knows
/// where each of its episodes goes.
fn data_files_of(lengths: &[u64], max_rows: u64, chunks_size: u64) -> Vec<At> {
    let (mut n, mut rows) = (0u64, 0u64);
    lengths
        .iter()
        .enumerate()
        .map(|(k, &len)| {
            if k > 0 && rows + len > max_rows {
                n += 1;
                rows = 0;
            }
            rows += len;
            nth(n, chunks_size)
        })
        .collect()
}

/// The data files; a shard writes its rows of each file it touches under the file's name.
struct DataFiles {
    base: PathBuf,
    schema: SchemaRef,
    /// Each episode's file (v3.0: rolled; v2.1: its own, numbered by the episode).
    at: Vec<At>,
    v21: Option<u64>,
    open: Option<(At, TableWriter)>,
    written: Vec<Written>,
}

impl DataFiles {
    fn start_episode(&mut self, e: usize) -> Result<At> {
        let at = self.at[e];
        if self.open.as_ref().is_some_and(|(a, _)| *a != at) {
            let (_, w) = self.open.take().expect("open");
            self.written.push(w.finish()?);
        }
        if self.open.is_none() {
            let p = match self.v21 {
                Some(chunks) => v21_path(
                    self.base.parent().expect("root"),
                    at.file as usize,
                    chunks,
                    None,
                ),
                None => at.path(&self.base, "parquet"),
            };
            let dir = p.parent().expect("chunk folder");
            crate::fsx::create_dir_all(dir)?;
            self.open = Some((at, TableWriter::create(&p, self.schema.clone(), 1 << 16)?));
        }
        Ok(at)
    }

    fn writer(&mut self) -> &mut TableWriter {
        &mut self.open.as_mut().expect("open").1
    }

    fn finish(mut self) -> Result<Vec<Written>> {
        if let Some((_, w)) = self.open.take() {
            self.written.push(w.finish()?);
        }
        Ok(self.written)
    }
}

/// What one episode contributes to the episodes table.
struct EpisodeRow {
    length: u64,
    tasks: Vec<String>,
    data: At,
    from: u64,
    videos: Vec<(At, f64)>,
    recording: usize,
    scene: &'static str,
    first_frame: u64,
    last_frame: u64,
    annotation: Option<usize>,
    /// Per feature, this episode's statistics.
    stats: Vec<stats::Flat>,
}

/// `stat -> per-dimension values`, in [`stats::STATS`] order.
type Summary = Vec<(&'static str, Vec<f64>)>;

/// A feature's summary from its columns' statistics (first at `at`), or its camera's histograms.
fn feature_summary(f: &Feature, cols: &[stats::Stats], img: &[stats::Image]) -> Summary {
    match f.kind {
        Kind::Video(c) => img[c].summary(),
        _ => stats::summary(cols),
    }
}

/// The statistics of every column in the dataset, built an episode at a time: the exact sums
/// and the values as a multiset (bounded by the distinct values, not the rows).
struct Totals {
    columns: Vec<(crate::derive::stats::Partial, stats::Multiset)>,
    /// The `index` column: 0..N-1 by construction, so its quantiles need no values kept (it
    /// is the one column whose values never repeat, one per output row).
    index: usize,
}

impl Totals {
    fn new(feats: &[Feature]) -> Totals {
        let mut at = 0;
        let mut index = usize::MAX;
        for f in feats {
            if f.name == "index" {
                index = at;
            }
            at += width(f);
        }
        Totals {
            columns: (0..at).map(|_| Default::default()).collect(),
            index,
        }
    }

    /// One finished episode: its values per column (left sorted), to its own statistics and
    /// into the totals; returns its features' summaries.
    fn episode(
        &mut self,
        feats: &[Feature],
        values: &mut [Vec<f64>],
        img: &[stats::Image],
    ) -> Vec<stats::Flat> {
        let index = self.index;
        let one = |(k, (col, (all, set))): (usize, (&mut Vec<f64>, &mut (_, stats::Multiset)))| {
            let (p, st) = stats::of_slice(col);
            crate::derive::stats::Partial::merge(all, &p);
            if k != index {
                set.extend(col);
            }
            col.clear();
            st
        };
        // Parallel over columns only where an episode is long enough to pay for it.
        let per: Vec<stats::Stats> = if values.first().map_or(0, Vec::len) > 4096 {
            values
                .par_iter_mut()
                .zip(self.columns.par_iter_mut())
                .enumerate()
                .map(one)
                .collect()
        } else {
            values
                .iter_mut()
                .zip(self.columns.iter_mut())
                .enumerate()
                .map(one)
                .collect()
        };
        summaries(feats, &per, img)
            .iter()
            .map(|s| stats::Flat::new(s))
            .collect()
    }

    /// A shard's totals for the merge: per column its exact sums and how many (value, count)
    /// runs follow in the values file; the runs of every column in order.
    fn shard_record(&mut self) -> (Vec<Value>, Vec<(f64, u64)>) {
        let mut all = Vec::new();
        let cols = self
            .columns
            .iter_mut()
            .map(|(p, set)| {
                let runs = set.runs();
                let n = runs.len();
                all.extend(runs);
                json!({"partial": p.to_json(), "runs": n})
            })
            .collect();
        (cols, all)
    }

    /// Shards' totals joined: sums merged exactly, values as one multiset.
    fn absorb_shard(&mut self, cols: &[Value], runs: &[(f64, u64)]) -> Result<()> {
        if cols.len() != self.columns.len() {
            return Err(Error::msg(format!(
                "a shard has statistics of {} columns, this dataset has {}",
                cols.len(),
                self.columns.len()
            )));
        }
        let mut at = 0usize;
        for ((p, set), c) in self.columns.iter_mut().zip(cols) {
            // (an empty shard's min and max are infinite: null in JSON)
            if c["partial"]["count"].as_u64() != Some(0) {
                let q = crate::derive::stats::Partial::from_json(&c["partial"])
                    .ok_or_else(|| Error::msg("a shard's column statistics are not readable"))?;
                crate::derive::stats::Partial::merge(p, &q);
            }
            let n = c["runs"].as_u64().unwrap_or(0) as usize;
            let part = runs
                .get(at..at + n)
                .ok_or_else(|| Error::msg("a shard's values file is shorter than its record"))?;
            set.absorb_runs(part);
            at += n;
        }
        Ok(())
    }

    /// The dataset's summary per feature.
    fn finish(mut self, feats: &[Feature], img: &[stats::Image]) -> Vec<Summary> {
        let cols: Vec<stats::Stats> = self
            .columns
            .par_iter_mut()
            .enumerate()
            .map(|(k, (p, set))| {
                if k == self.index {
                    // numpy's sorted 0..N-1, position i holding i
                    stats::of_positions(p, &|i| i as f64)
                } else {
                    stats::of_multiset(p, set)
                }
            })
            .collect();
        summaries(feats, &cols, img)
    }
}

/// Each feature's summary from the statistics of all columns (features' columns in order).
fn summaries(feats: &[Feature], cols: &[stats::Stats], img: &[stats::Image]) -> Vec<Summary> {
    let mut at = 0;
    feats
        .iter()
        .map(|f| {
            let s = feature_summary(f, &cols[at..at + width(f)], img);
            at += width(f);
            s
        })
        .collect()
}

/// Columns (one per dimension) of a feature's values; videos have none.
fn width(f: &Feature) -> usize {
    match f.kind {
        Kind::Vector(n) => n,
        Kind::Int | Kind::Float => 1,
        Kind::Video(_) => 0,
    }
}

/// A chunk of one episode's state frames as read.
struct Chunk {
    episode: usize,
    frames: Vec<Frame>,
}

/// Frames read per parallel batch (the camera frames of 128 frames are ~17 MB).
const READ_CHUNK: u64 = 128;

/// Read the state frames of episodes `range` in order on a thread of its own (inflating in
/// parallel on the rayon pool), handing chunks to `f` on this thread.
fn read_episodes(
    s: &Split,
    plan: &Plan,
    range: std::ops::Range<usize>,
    mut f: impl FnMut(Chunk) -> Result<()>,
) -> Result<()> {
    let stopped = || Error::msg("the writer stopped");
    std::thread::scope(|scope| {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Result<Chunk>>(4);
        // Annotation windows overlap (CALVIN's do, and 40,000 windows over 70 frames would
        // read each frame ~36,000 times): their state frames are read once per recording.
        let overlapping = plan.episodes.iter().any(|e| e.annotation.is_some());
        let mut cache = FrameCache::default();
        scope.spawn(move || {
            for k in range {
                let ep = &plan.episodes[k];
                let rec = &s.episodes[ep.recording];
                let send = |frames: &[Frame]| {
                    tx.send(Ok(Chunk {
                        episode: k,
                        frames: frames.to_vec(),
                    }))
                    .map_err(|_| stopped())
                };
                let r = if overlapping {
                    cache.frames(s, ep).and_then(|frames| {
                        frames.chunks((READ_CHUNK * 4) as usize).try_for_each(send)
                    })
                } else {
                    s.for_each_chunk_in(rec, ep.first, ep.last, READ_CHUNK * 4, send)
                };
                if let Err(e) = r {
                    let _ = tx.send(Err(e));
                    return;
                }
            }
        });
        for c in rx {
            f(c?)?;
        }
        Ok(())
    })
}

/// The state frames of one recording read so far (at most the recording: 360 bytes a frame).
#[derive(Default)]
struct FrameCache {
    recording: Option<usize>,
    frames: std::collections::BTreeMap<u64, Frame>,
}

impl FrameCache {
    /// The episode's frames, reading only those not read before in this recording.
    fn frames(&mut self, s: &Split, ep: &episodes::Episode) -> Result<Vec<Frame>> {
        if self.recording != Some(ep.recording) {
            self.frames.clear();
            self.recording = Some(ep.recording);
        }
        let rec = &s.episodes[ep.recording];
        let mut i = ep.first;
        while i <= ep.last {
            if self.frames.contains_key(&i) {
                i += 1;
                continue;
            }
            // the run of frames not yet read, from i on; a Parquet or MCAP source reads a
            // whole recording for any of its frames, so it is read whole, once
            let (i0, end) = match s.store {
                FrameStore::Npz(_) => (
                    i,
                    self.frames
                        .range(i..=ep.last)
                        .next()
                        .map_or(ep.last, |(&f, _)| f - 1),
                ),
                _ => (rec.start, rec.end),
            };
            let frames = &mut self.frames;
            s.for_each_chunk_in(rec, i0, end, READ_CHUNK * 4, |c| {
                frames.extend(c.iter().map(|f| (f.frame, f.clone())));
                Ok(())
            })?;
            i = end.max(i) + 1;
        }
        (ep.first..=ep.last)
            .map(|f| {
                self.frames.get(&f).cloned().ok_or_else(|| {
                    Error::msg(format!(
                        "internal error: frame {f} of recording {} was not read",
                        rec.index
                    ))
                })
            })
            .collect()
    }
}

/// Frames `first..=last` with the cameras `cams`, one open and one read of each npz, a parallel
/// batch at a time (also `--to rlds`'s reader).
pub fn read_images(
    tree: &crate::source::calvin::Tree,
    dir: &Path,
    first: u64,
    last: u64,
    cams: &[(&str, Key)],
    mut f: impl FnMut(Vec<Frame>, Vec<Vec<Vec<u8>>>) -> Result<()>,
) -> Result<()> {
    let keys: Vec<Key> = npz::STATE
        .iter()
        .copied()
        .chain(cams.iter().map(|c| c.1))
        .collect();
    let mut start = first;
    while start <= last {
        crate::cancel::check()?;
        let end = (start + READ_CHUNK - 1).min(last);
        let got: Vec<(Frame, Vec<Vec<u8>>)> = (start..=end)
            .into_par_iter()
            .map(|i| {
                let p = npz::frame_file(dir, i);
                crate::error::catch(&p, || {
                    let z = tree.npz(dir, i)?;
                    let mut bufs = z.members(&keys)?;
                    let fr = z.frame_from(i, &bufs[..4])?;
                    let mut out = Vec::with_capacity(cams.len());
                    for (c, (_, key)) in cams.iter().enumerate() {
                        let buf = std::mem::take(&mut bufs[4 + c]);
                        let r = z.data_in(*key, &buf)?;
                        out.push(buf[r].to_vec());
                    }
                    Ok((fr, out))
                })
            })
            .collect::<Result<_>>()?;
        let (frames, images) = got.into_iter().unzip();
        f(frames, images)?;
        start = end + 1;
    }
    Ok(())
}

fn mib(mb: f64) -> f64 {
    mb * (1u64 << 20) as f64
}

/// An integral size as LeRobot writes it (100, not 100.0).
fn json_number(x: f64) -> Value {
    if x.fract() == 0.0 && x.abs() < 1e15 {
        json!(x as i64)
    } else {
        json!(x)
    }
}

fn fixed_list(values: Vec<f32>, n: usize) -> ArrayRef {
    Arc::new(FixedSizeListArray::new(
        item(DataType::Float32),
        n as i32,
        Arc::new(Float32Array::from(values)),
        None,
    ))
}

/// What a shard writes of a split beside its rows (`meta/calvin_shard.json`, read by merge).
pub const SHARD_JSON: &str = "calvin_shard.json";
/// Its values for the exact quantiles: float64 `[n, 2]` (value, count) runs per column.
pub const SHARD_VALUES: &str = "calvin_shard_values.npy";
/// A shard's encoded segments: `segments/<camera>/segment-NNNNNN.mp4`.
pub const SEGMENTS: &str = "segments";

/// Write one split as a LeRobot dataset into `root` (a shard: its share of the episodes, to be
/// merged); returns every file written.
pub fn write_split(
    s: &Split,
    o: &Options,
    root: &Path,
    shard: Option<Shard>,
    progress: &dyn Fn(u64),
    warn: &dyn Fn(String),
) -> Result<Vec<Written>> {
    let plan = plan_split(s, o, warn)?;
    let lengths: Vec<u64> = plan.episodes.iter().map(|e| e.len()).collect();
    // The units a shard takes whole: segments with videos, episodes without.
    let units: Vec<(usize, usize)> = match o.video {
        // v2.1 has a video file per episode: a segment per episode
        Some(_) if o.version == Version::V21 => segments::segments(&lengths, 1),
        Some(_) => segments::segments(&lengths, o.segment_frames),
        None => (0..lengths.len()).map(|k| (k, k + 1)).collect(),
    };
    let (u0, u1) = match shard {
        Some(sh) => {
            let w: Vec<u64> = units
                .iter()
                .map(|&(a, b)| lengths[a..b].iter().sum())
                .collect();
            segments::share(&w, sh)
        }
        None => (0, units.len()),
    };
    // (an empty share sits where the next shard's starts)
    let at = |u: usize| units.get(u).map_or(plan.episodes.len(), |x| x.0);
    let eps = at(u0)..at(u1);
    let mut w = SplitWriter::open(s, o, root, &plan, &lengths, eps.start, shard.is_some());
    if o.video.is_some() {
        encode_segments(s, o, &plan, &units, u0..u1, &w.segment_dirs(), |seg| {
            w.segment(seg, progress)
        })?;
    } else {
        read_episodes(s, &plan, eps.clone(), |c| {
            if w.rows.len() == c.episode - w.first_episode {
                w.end_episode()?;
                w.start_episode(c.episode, Vec::new())?;
            }
            w.write_data(&c)?;
            progress(c.frames.len() as u64);
            Ok(())
        })?;
        w.end_episode()?;
    }
    w.finish(&units[u0..u1])
}

/// One episode of an encoded segment: its state frames and per-camera pixel histograms.
struct EpisodeFrames {
    frames: Vec<Frame>,
    hist: Vec<stats::Image>,
}

/// One segment, encoded: its episodes (plan indices from `first`) and its files per camera.
struct Segment {
    index: usize,
    first: usize,
    episodes: Vec<EpisodeFrames>,
    files: Vec<segments::Encoded>,
}

/// Encode segments `range` of `units`, up to `o.jobs` at once (each: read its frames, both
/// cameras into their own ffmpeg), handing each finished segment to `f` in order.
fn encode_segments(
    s: &Split,
    o: &Options,
    plan: &Plan,
    units: &[(usize, usize)],
    range: std::ops::Range<usize>,
    dirs: &[PathBuf],
    mut f: impl FnMut(Segment) -> Result<()>,
) -> Result<()> {
    let FrameStore::Npz(dir) = &s.store else {
        unreachable!("checked by plan_split")
    };
    let vo = o.video.as_ref().expect("videos");
    let cams = cameras(o.depth);
    let sizes: Vec<(u32, u32)> = cams
        .iter()
        .map(|(_, k)| (k.shape[1] as u32, k.shape[0] as u32))
        .collect();
    let next = std::sync::atomic::AtomicUsize::new(range.start);
    let stop = std::sync::atomic::AtomicBool::new(false);
    let one = |i: usize| -> Result<Segment> {
        let (a, b) = units[i];
        let mut enc = segments::start(dirs, i, &sizes, vo)?;
        debug_assert_eq!(enc.len(), cams.len());
        let mut episodes = Vec::with_capacity(b - a);
        for ep in &plan.episodes[a..b] {
            let mut e = EpisodeFrames {
                frames: Vec::with_capacity(ep.len() as usize),
                hist: vec![stats::Image::default(); cams.len()],
            };
            read_images(&s.tree, dir, ep.first, ep.last, cams, |frames, images| {
                // Per frame and camera, in parallel: its statistics, and the bytes for the
                // encoder (RGB as read, depth as 12-bit codes).
                let per: Vec<(Vec<stats::Image>, Vec<Vec<u8>>)> = images
                    .into_par_iter()
                    .map(|im| {
                        let mut hs = vec![stats::Image::default(); im.len()];
                        let bytes = im
                            .into_iter()
                            .enumerate()
                            .map(|(c, b)| {
                                if is_depth(c) {
                                    hs[c].add_depth(&b)
                                } else {
                                    hs[c].add(&b);
                                    b
                                }
                            })
                            .collect();
                        (hs, bytes)
                    })
                    .collect();
                for (hs, _) in &per {
                    for (acc, h) in e.hist.iter_mut().zip(hs) {
                        acc.absorb(h);
                    }
                }
                for (cam, en) in enc.iter_mut().enumerate() {
                    for (_, bytes) in &per {
                        // A signal stops the run within a frame's encoding.
                        crate::cancel::check()?;
                        en.push(&bytes[cam])?;
                    }
                }
                e.frames.extend(frames);
                Ok(())
            })?;
            episodes.push(e);
        }
        let frames: u64 = plan.episodes[a..b].iter().map(|e| e.len()).sum();
        let files = enc
            .into_iter()
            .map(|en| {
                let path = en.path().to_path_buf();
                en.finish().map(|bytes| segments::Encoded {
                    path,
                    bytes,
                    frames,
                    index: i,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Segment {
            index: i,
            first: a,
            episodes,
            files,
        })
    };
    let jobs = o.jobs.max(1).min(range.len().max(1));
    std::thread::scope(|scope| {
        let (tx, rx) = std::sync::mpsc::channel::<Result<Segment>>();
        for _ in 0..jobs {
            let tx = tx.clone();
            let (next, stop, one) = (&next, &stop, &one);
            scope.spawn(move || loop {
                use std::sync::atomic::Ordering::SeqCst;
                let i = next.fetch_add(1, SeqCst);
                if i >= range.end || stop.load(SeqCst) {
                    return;
                }
                let r = one(i);
                let failed = r.is_err();
                if tx.send(r).is_err() || failed {
                    stop.store(true, SeqCst);
                    return;
                }
            });
        }
        drop(tx);
        // Segments finish out of order: each is handed on when all before it are.
        let mut waiting = std::collections::BTreeMap::new();
        let mut want = range.start;
        let r = (|| {
            for seg in &rx {
                let seg = seg?;
                waiting.insert(seg.index, seg);
                while let Some(seg) = waiting.remove(&want) {
                    f(seg)?;
                    want += 1;
                }
            }
            Ok(())
        })();
        if r.is_err() {
            stop.store(true, std::sync::atomic::Ordering::SeqCst);
        }
        // (the workers end: they see `stop`, or the receiver is dropped with the scope)
        drop(rx);
        r
    })
}

/// The split's LeRobot episodes, refusing videos from a source without camera frames and
/// warning about recordings the annotations layout leaves out.
fn plan_split(s: &Split, o: &Options, warn: &dyn Fn(String)) -> Result<Plan> {
    if o.video.is_some() && !matches!(s.store, FrameStore::Npz(_)) {
        return Err(Error::new(
            &s.dir,
            "LeRobot videos are made from CALVIN's npz camera frames, which this source does not \
             hold: convert the npz folder, or pass --images none for a state-only dataset",
        ));
    }
    let plan = episodes::plan(s, &o.lang_folder, o.layout, o.task_text)?;
    if !plan.unannotated.is_empty() {
        let frames: u64 = plan.unannotated.iter().map(|&i| s.episodes[i].len()).sum();
        warn(format!(
            "{}: {} of {} recordings ({frames} frames) have no language annotation and are left \
             out of the annotations layout (--lerobot-episodes recordings keeps every frame)",
            s.name,
            plan.unannotated.len(),
            s.episodes.len()
        ));
    }
    Ok(plan)
}

/// The skeleton of every episode's row (no statistics, no videos): what the annotations table
/// needs of the episodes, the same in every shard.
fn skeleton_rows(s: &Split, plan: &Plan) -> Vec<EpisodeRow> {
    let mut from = 0;
    plan.episodes
        .iter()
        .map(|ep| {
            let r = EpisodeRow {
                length: ep.len(),
                tasks: Vec::new(),
                data: At::default(),
                from,
                videos: Vec::new(),
                recording: ep.recording,
                scene: s.episodes[ep.recording].scene.letter(),
                first_frame: ep.first,
                last_frame: ep.last,
                annotation: ep.annotation,
                stats: Vec::new(),
            };
            from += ep.len();
            r
        })
        .collect()
}

/// One split's dataset as it is written: the data and video files, the episodes so far, and
/// the statistics of the current episode and of the whole split.
struct SplitWriter<'a> {
    s: &'a Split,
    o: &'a Options,
    plan: &'a Plan,
    root: PathBuf,
    meta: PathBuf,
    feats: Vec<Feature>,
    schema: SchemaRef,
    data: DataFiles,
    /// A single run's video files per camera (a shard keeps its segments for the merge).
    placers: Vec<segments::Placer>,
    sharded: bool,
    /// The plan index of `rows[0]`.
    first_episode: usize,
    rows: Vec<EpisodeRow>,
    /// Rows whose statistics are done.
    ended: usize,
    /// The dataset's frame index of the next frame.
    index: u64,
    /// The current episode's stored values per non-video column, in row order; at its end
    /// they become its statistics and join `totals`.
    values: Vec<Vec<f64>>,
    totals: Totals,
    /// The current episode's pixel histograms per camera, and the dataset's.
    hist: Vec<stats::Image>,
    all_images: Vec<stats::Image>,
    table: tables::Table,
    /// Per camera, the shard's segments as encoded (index, frames, bytes).
    segs: Vec<(usize, u64, Vec<u64>)>,
}

impl<'a> SplitWriter<'a> {
    #[allow(clippy::too_many_arguments)]
    fn open(
        s: &'a Split,
        o: &'a Options,
        root: &Path,
        plan: &'a Plan,
        lengths: &[u64],
        first_episode: usize,
        sharded: bool,
    ) -> SplitWriter<'a> {
        let feats = features(o);
        let schema = data_schema(&feats);
        // Uncompressed bytes of a data row: 4 per float32, 8 per int64.
        let row_bytes: u64 = feats
            .iter()
            .map(|f| match f.kind {
                Kind::Vector(n) => 4 * n as u64,
                Kind::Float => 4,
                Kind::Int => 8,
                Kind::Video(_) => 0,
            })
            .sum();
        let max_rows = ((mib(o.data_files_size_in_mb) / row_bytes as f64) as u64).max(1);
        let data = DataFiles {
            base: root.join("data"),
            schema: schema.clone(),
            at: match o.version {
                Version::V30 => data_files_of(lengths, max_rows, o.chunks_size),
                Version::V21 => (0..lengths.len() as u64)
                    .map(|e| At {
                        chunk: e / o.chunks_size,
                        file: e,
                    })
                    .collect(),
            },
            v21: (o.version == Version::V21).then_some(o.chunks_size),
            open: None,
            written: Vec::new(),
        };
        let placers = match (&o.video, sharded) {
            (Some(_), false) => cameras(o.depth)
                .iter()
                .map(|(name, _)| {
                    segments::Placer::new(
                        root,
                        name,
                        o.version,
                        mib(o.video_files_size_in_mb),
                        o.chunks_size,
                        true,
                    )
                })
                .collect(),
            _ => Vec::new(),
        };
        let meta = root.join("meta");
        let ncols = feats.iter().map(width).sum();
        let ncams = if o.video.is_some() {
            cameras(o.depth).len()
        } else {
            0
        };
        SplitWriter {
            s,
            o,
            plan,
            root: root.to_path_buf(),
            table: match o.version {
                Version::V30 => tables::Table::V30(Box::new(tables::EpisodesTable::new(
                    &meta.join("episodes"),
                    &feats,
                    o,
                    first_episode,
                ))),
                Version::V21 => {
                    tables::Table::V21(tables::EpisodesJsonl::new(&meta, first_episode))
                }
            },
            meta,
            values: vec![Vec::new(); ncols],
            totals: Totals::new(&feats),
            hist: vec![stats::Image::default(); ncams],
            all_images: vec![stats::Image::default(); ncams],
            rows: Vec::new(),
            ended: 0,
            index: lengths[..first_episode].iter().sum(),
            first_episode,
            feats,
            schema,
            data,
            placers,
            sharded,
            segs: Vec::new(),
        }
    }

    /// Where segments are encoded: a shard's own folder, or a hidden one a single run empties.
    fn segment_dirs(&self) -> Vec<PathBuf> {
        let base = if self.sharded {
            self.root.join(SEGMENTS)
        } else {
            self.root.join(".segments")
        };
        cameras(self.o.depth)
            .iter()
            .map(|(name, _)| base.join(name))
            .collect()
    }

    /// A finished segment: placed in its video files (a single run) and its episodes written.
    fn segment(&mut self, seg: Segment, progress: &dyn Fn(u64)) -> Result<()> {
        let mut placed = Vec::new();
        for (cam, file) in seg.files.iter().enumerate() {
            placed.push(match self.placers.get_mut(cam) {
                Some(p) => p.add(file)?,
                // a shard: the segment itself stands for its file, merge places it
                None => (
                    At {
                        chunk: 0,
                        file: seg.index as u64,
                    },
                    0,
                ),
            });
        }
        if self.sharded {
            self.segs.push((
                seg.index,
                seg.files.first().map_or(0, |f| f.frames),
                seg.files.iter().map(|f| f.bytes).collect(),
            ));
        }
        let mut within = 0u64;
        for (k, ep) in seg.episodes.into_iter().enumerate() {
            let e = seg.first + k;
            let vids = placed
                .iter()
                .map(|&(at, before)| (at, (before + within) as f64 / FPS as f64))
                .collect();
            self.start_episode(e, vids)?;
            for c in ep.frames.chunks((READ_CHUNK * 4) as usize) {
                self.write_data(&Chunk {
                    episode: e,
                    frames: c.to_vec(),
                })?;
            }
            self.hist = ep.hist;
            progress(ep.frames.len() as u64);
            within += self.plan.episodes[e].len();
            self.end_episode()?;
        }
        Ok(())
    }

    /// Episode `e` of the plan begins: its place in the data and video files.
    fn start_episode(&mut self, e: usize, videos: Vec<(At, f64)>) -> Result<()> {
        let ep = &self.plan.episodes[e];
        let rec = &self.s.episodes[ep.recording];
        let at = self.data.start_episode(e)?;
        self.rows.push(EpisodeRow {
            length: ep.len(),
            tasks: ep
                .tasks()
                .iter()
                .map(|&t| self.plan.tasks[t as usize].clone())
                .collect(),
            data: at,
            from: self.index,
            videos,
            recording: ep.recording,
            scene: rec.scene.letter(),
            first_frame: ep.first,
            last_frame: ep.last,
            annotation: ep.annotation,
            stats: Vec::new(),
        });
        Ok(())
    }

    /// The last episode of `rows` is complete: its statistics, then the episodes table.
    fn end_episode(&mut self) -> Result<()> {
        if self.ended == self.rows.len() {
            return Ok(());
        }
        self.ended = self.rows.len();
        if let Some(r) = self.rows.last_mut() {
            r.stats = self
                .totals
                .episode(&self.feats, &mut self.values, &self.hist);
            for (a, b) in self.all_images.iter_mut().zip(self.hist.iter()) {
                a.absorb(b);
            }
            self.hist
                .iter_mut()
                .for_each(|h| *h = stats::Image::default());
            self.table.add(&self.feats, &mut self.rows, self.o)?;
        }
        Ok(())
    }

    /// A chunk's data rows, and its values for the episode's statistics.
    fn write_data(&mut self, c: &Chunk) -> Result<()> {
        let ep = &self.plan.episodes[c.episode];
        let rec = &self.s.episodes[ep.recording];
        let n = c.frames.len();
        let mut cols: [Vec<f32>; 3] = Default::default();
        let mut ints: [Vec<i64>; 5] = Default::default();
        let mut ts = Vec::with_capacity(n);
        for fr in &c.frames {
            let fi = fr.frame - ep.first;
            let task = ep.task_at(fi);
            let vals = frame_values(self.o, fr, rec.scene);
            let t = (fi as f64 / FPS as f64) as f32;
            ts.push(t);
            let iv = [
                fi as i64,
                c.episode as i64,
                self.index as i64,
                task as i64,
                fr.frame as i64,
            ];
            // The value columns in feature order: 3 vectors, timestamp, the 5 ints.
            let mut k = self.values.iter_mut();
            for (col, v) in cols.iter_mut().zip(&vals) {
                col.extend_from_slice(v);
                for (&y, dst) in v.iter().zip(&mut k) {
                    dst.push(y as f64);
                }
            }
            k.next().expect("timestamp").push(t as f64);
            for ((col, &v), dst) in ints.iter_mut().zip(&iv).zip(k) {
                col.push(v);
                dst.push(v as f64);
            }
            self.index += 1;
        }
        let mut arrays: Vec<ArrayRef> = Vec::with_capacity(self.schema.fields().len());
        for (col, w) in cols.into_iter().zip([15, 24, 7]) {
            arrays.push(fixed_list(col, w));
        }
        arrays.push(Arc::new(Float32Array::from(ts)));
        for col in ints {
            arrays.push(Arc::new(Int64Array::from(col)));
        }
        let batch = RecordBatch::try_new(self.schema.clone(), arrays)
            .map_err(|e| Error::msg(format!("internal error: data batch: {e}")))?;
        self.data.writer().write(&batch)
    }

    /// Close the data and video files, then the meta folder: episodes, tasks, annotations,
    /// and a single run's stats.json and info.json, or a shard's record for the merge.
    fn finish(mut self, units: &[(usize, usize)]) -> Result<Vec<Written>> {
        drop(std::mem::take(&mut self.values));
        let (s, o, meta) = (self.s, self.o, self.meta.clone());
        let mut written = self.data.finish()?;
        let mut video_info = Vec::new();
        for (c, (p, (_, key))) in self.placers.iter_mut().zip(cameras(o.depth)).enumerate() {
            p.close()?;
            written.extend(p.written.iter().cloned());
            let vo = o.video.as_ref().expect("videos");
            let (w, h) = (key.shape[1] as u32, key.shape[0] as u32);
            video_info.push(match p.first_file() {
                Some(f) => video::probe(&f, vo, w, h, FPS, is_depth(c)),
                None => Value::Null,
            });
        }
        if !self.sharded && o.video.is_some() {
            let _ = std::fs::remove_dir_all(self.root.join(".segments"));
        }
        written.extend(self.table.finish(&self.feats, &mut self.rows, o)?);
        crate::fsx::create_dir_all(&meta)?;
        written.push(match o.version {
            Version::V30 => tables::write_tasks(&meta.join("tasks.parquet"), &self.plan.tasks)?,
            Version::V21 => tables::write_tasks_jsonl(&meta.join("tasks.jsonl"), &self.plan.tasks)?,
        });
        written.push(tables::write_annotations(
            &meta.join("calvin_annotations.parquet"),
            s,
            self.plan,
            &skeleton_rows(s, self.plan),
        )?);
        let episodes = self.plan.episodes.len();
        let frames: u64 = self.plan.episodes.iter().map(|e| e.len()).sum();
        let mut json_files = vec!["calvin.json"];
        if self.sharded {
            // The merge probes the files it makes for each camera's codec.
            let vi = vec![Value::Null; self.hist.len()];
            let info = info_json(s, o, &self.feats, &vi, episodes, frames, self.plan);
            let (cols, runs) = self.totals.shard_record();
            let mut npy = crate::sink::npy::NpyWriter::create(
                &meta.join(SHARD_VALUES),
                "<f8",
                &[runs.len() as u64, 2],
            )?;
            for (v, c) in runs {
                npy.push_f64(&[v, c as f64])?;
            }
            written.push(npy.finish()?);
            let rec = json!({
                "episodes": [self.first_episode, self.first_episode + self.rows.len()],
                "total_episodes": episodes,
                "total_frames": frames,
                "units": [units.first().map_or(0, |u| u.0), units.last().map_or(0, |u| u.1)],
                "segments": self.segs.iter().map(|(i, f, b)| json!({"index": i, "frames": f, "bytes": b})).collect::<Vec<_>>(),
                "action": o.action,
                "version": o.version,
                "video": o.video.is_some(),
                "depth": o.depth,
                "chunks_size": o.chunks_size,
                "video_files_size_in_mb": o.video_files_size_in_mb,
                "info": info,
                "columns": cols,
                "images": self.all_images.iter().map(|i| json!({
                    "frames": i.frames,
                    "hist": i.hist.iter().map(|h| h.to_vec()).collect::<Vec<_>>(),
                    "depth": i.depth.as_ref().map(|d| json!({"partial": d.partial.to_json(), "codes": d.codes})),
                })).collect::<Vec<_>>(),
            });
            write_json(&meta.join(SHARD_JSON), &rec)?;
            json_files.push(SHARD_JSON);
        } else {
            let total = self.totals.finish(&self.feats, &self.all_images);
            write_json(&meta.join("stats.json"), &stats_json(&self.feats, &total))?;
            let info = info_json(s, o, &self.feats, &video_info, episodes, frames, self.plan);
            write_json(&meta.join("info.json"), &info)?;
            json_files.extend(["stats.json", "info.json"]);
        }
        write_json(&meta.join("calvin.json"), &calvin_json(s, o, self.plan))?;
        for f in json_files {
            written.push(Written::of(&meta.join(f), 0)?);
        }
        // a shard's segments, for its manifest (merge checks them like every file)
        let segs = self.root.join(SEGMENTS);
        if self.sharded && segs.is_dir() {
            for f in crate::sink::output::files_below(&segs, &segs)? {
                written.push(Written::of(&segs.join(f), 0)?);
            }
        }
        Ok(written)
    }
}

/// meta/stats.json from every feature's summary.
fn stats_json(feats: &[Feature], total: &[Summary]) -> Value {
    let mut st = serde_json::Map::new();
    for (f, sum) in feats.iter().zip(total) {
        let image = matches!(f.kind, Kind::Video(_));
        st.insert(f.name.to_string(), stats::to_json(sum, image));
    }
    Value::Object(st)
}

/// meta/info.json: LeRobot's description of the dataset and its features.
fn info_json(
    s: &Split,
    o: &Options,
    feats: &[Feature],
    video_info: &[Value],
    episodes: usize,
    frames: u64,
    plan: &Plan,
) -> Value {
    let mut fj = serde_json::Map::new();
    for f in feats {
        let (dtype, shape) = match f.kind {
            Kind::Vector(n) => ("float32", json!([n])),
            Kind::Float => ("float32", json!([1])),
            Kind::Int => ("int64", json!([1])),
            Kind::Video(c) => {
                let k = VIDEOS[c].1;
                // a depth map has one channel (CALVIN stores it as [H, W])
                let ch = if is_depth(c) { 1 } else { k.shape[2] };
                ("video", json!([k.shape[0], k.shape[1], ch]))
            }
        };
        let mut d = json!({"dtype": dtype, "shape": shape, "names": f.names});
        if let Kind::Video(c) = f.kind {
            d["info"] = video_info[c].clone();
        }
        fj.insert(f.name.to_string(), d);
    }
    let split_key = if s.name == "training" {
        "train"
    } else {
        s.name.as_str()
    };
    if o.version == Version::V21 {
        let cams = if o.video.is_some() {
            cameras(o.depth).len()
        } else {
            0
        };
        return json!({
            "codebase_version": Version::V21.codebase(),
            "robot_type": ROBOT_TYPE,
            "total_episodes": episodes,
            "total_frames": frames,
            "total_tasks": plan.tasks.len(),
            "total_videos": episodes * cams,
            "total_chunks": (episodes as u64).div_ceil(o.chunks_size),
            "chunks_size": o.chunks_size,
            "fps": FPS,
            "splits": {split_key: format!("0:{episodes}")},
            "data_path": V21_DATA,
            "video_path": o.video.as_ref().map(|_| V21_VIDEO),
            "features": fj,
        });
    }
    json!({
        "codebase_version": CODEBASE_VERSION,
        "robot_type": ROBOT_TYPE,
        "total_episodes": episodes,
        "total_frames": frames,
        "total_tasks": plan.tasks.len(),
        "chunks_size": o.chunks_size,
        "data_files_size_in_mb": json_number(o.data_files_size_in_mb),
        "video_files_size_in_mb": json_number(o.video_files_size_in_mb),
        "fps": FPS,
        "splits": {split_key: format!("0:{episodes}")},
        "data_path": format!("data/{CHUNK_FILE}.parquet"),
        "video_path": o.video.as_ref().map(|_| format!("videos/{{video_key}}/{CHUNK_FILE}.mp4")),
        "features": fj,
    })
}

/// meta/calvin.json: what LeRobot has no place for, where the dataset came from and how it
/// was cut.
fn calvin_json(s: &Split, o: &Options, plan: &Plan) -> Value {
    json!({
        "tool": "calvin-tool",
        "version": env!("CARGO_PKG_VERSION"),
        "source": o.source,
        "split": s.name,
        "episodes": o.layout,
        "task_text": o.task_text,
        "action": o.action,
        "lang_folder": o.lang_folder,
        "video": o.video,
        "depth": o.depth,
        "lerobot_version": o.version,
        "block_order": "colour",
        "play_task": episodes::PLAY_TASK,
        "unannotated_recordings": plan.unannotated,
        "conventions": crate::model::conventions(),
    })
}

/// `--to lerobot`: a LeRobot dataset per split in OUT/lerobot/<split>.
pub struct LerobotSink {
    /// Its `source` is the feed's.
    pub opts: Options,
}

impl crate::sink::Sink for LerobotSink {
    fn target(&self) -> &'static str {
        "lerobot"
    }

    fn keys(&self) -> Vec<Key> {
        let mut keys = npz::STATE.to_vec();
        if self.opts.video.is_some() {
            keys.extend(cameras(self.opts.depth).iter().map(|(_, k)| *k));
        }
        keys
    }

    fn split(
        &mut self,
        feed: &dyn crate::sink::Feed,
        out: &crate::sink::output::Output,
    ) -> Result<Vec<Written>> {
        let s = feed.split();
        let root = out.dir().join("lerobot").join(&s.name);
        crate::fsx::create_dir_all(&root)?;
        let total: u64 = match self.opts.layout {
            Layout::Recordings => s.frame_count(),
            Layout::Annotations => s.lang_folder(&self.opts.lang_folder).map_or(0, |l| {
                l.annotations
                    .iter()
                    .map(|x| x.end.saturating_sub(x.start))
                    .sum()
            }),
        };
        let pb = feed.bar(total, "lerobot");
        // A warning (frames left out of a layout) shows under --quiet too.
        let opts = Options {
            source: feed.source().to_string(),
            ..self.opts.clone()
        };
        let w = write_split(s, &opts, &root, feed.shard(), &|n| pb.inc(n), &|m| {
            pb.suspend(|| crate::note!("warning: {m}"));
        });
        pb.finish_and_clear();
        // Name files where they will be (OUT/...), not in the staging folder that is about to go.
        w.map_err(|mut e| {
            if let Some(rel) = e.path.as_ref().and_then(|p| p.strip_prefix(out.dir()).ok()) {
                e.path = Some(out.final_dir().join(rel));
            }
            e
        })
    }

    fn manifest(&self) -> Option<(&'static str, Value)> {
        Some((
            "lerobot",
            serde_json::json!({
                "codebase_version": self.opts.version.codebase(),
                "episodes": self.opts.layout,
                "task_text": self.opts.task_text,
                "action": self.opts.action,
                "videos": self.opts.video,
                "depth": self.opts.depth,
            }),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Files roll within a chunk folder until it holds `chunks_size`, then into the next folder.
    #[test]
    fn chunk_and_file_indices_roll_like_lerobots() {
        let mut at = At::default();
        let mut seen = Vec::new();
        for _ in 0..5 {
            seen.push((at.chunk, at.file));
            at = at.next(2);
        }
        assert_eq!(seen, [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0)]);
        assert_eq!(
            At { chunk: 1, file: 7 }.path(Path::new("d"), "mp4"),
            Path::new("d/chunk-001/file-007.mp4")
        );
    }

    #[test]
    fn sizes_are_written_as_lerobot_writes_them() {
        assert_eq!(json_number(100.0), json!(100));
        assert_eq!(json_number(0.05), json!(0.05));
    }
}
