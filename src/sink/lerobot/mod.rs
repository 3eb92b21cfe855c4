//! A CALVIN split as a LeRobot v3.0 dataset (`convert --to lerobot`, docs/lerobot.md).
//!
//! LeRobot's own code is the spec (`src/lerobot/datasets/` of huggingface/lerobot): `meta/info.json`,
//! `meta/stats.json`, `meta/tasks.parquet` (a pandas frame indexed by the task text),
//! `meta/episodes/chunk-XXX/file-XXX.parquet`, `data/chunk-XXX/file-XXX.parquet` and, with cameras,
//! `videos/<key>/chunk-XXX/file-XXX.mp4`. Episodes are written in order, frames read in parallel by
//! a reader thread while this one writes; files roll between episodes at the size limits, as
//! LeRobot's writer rolls them.

pub mod episodes;
pub mod stats;
mod tables;
pub mod video;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{ArrayRef, FixedSizeListArray, Float32Array, Int64Array, RecordBatch};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use rayon::prelude::*;
use serde_json::{json, Value};

use crate::error::{Error, IoContext, Result};
use crate::model::{BlockOrder, Frame};
use crate::schema;
use crate::sink::parquet::TableWriter;
use crate::sink::{write_json, Written};
use crate::source::calvin::npz::{self, Key};
use crate::source::{FrameStore, Split};
use episodes::{Layout, Plan, TaskText};
use video::{Encoder, VideoOptions};

pub const CODEBASE_VERSION: &str = "v3.0";
pub const FPS: u32 = 30;
pub const ROBOT_TYPE: &str = "franka";
const CHUNK_FILE: &str = "chunk-{chunk_index:03d}/file-{file_index:03d}";

/// `--lerobot-action`
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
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
    pub source: String,
}

/// The two RGB cameras, as LeRobot video features.
pub const CAMERAS: [(&str, Key); 2] = [
    ("observation.images.static", npz::RGB_STATIC),
    ("observation.images.gripper", npz::RGB_GRIPPER),
];

/// What a feature holds.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    /// float32 vector of this width
    Vector(usize),
    /// int64 or float32 scalar
    Int,
    Float,
    /// camera index into [`CAMERAS`]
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
    let names = |v: Vec<schema::Field>| Some(v.into_iter().map(|f| f.name).collect());
    let action = match o.action {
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
    if o.video.is_some() {
        for (i, (name, _)) in CAMERAS.iter().enumerate() {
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
#[derive(Debug, Clone, Copy, Default)]
struct At {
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

/// The data files: rolled between episodes when the next episode would pass the size limit
/// (estimated from the uncompressed row width, as LeRobot estimates from its files).
struct DataFiles {
    base: PathBuf,
    schema: SchemaRef,
    at: At,
    rows: u64,
    max_rows: u64,
    chunks_size: u64,
    writer: Option<TableWriter>,
    written: Vec<Written>,
}

impl DataFiles {
    fn start_episode(&mut self, len: u64) -> Result<At> {
        if self.writer.is_some() && self.rows + len > self.max_rows {
            self.written
                .push(self.writer.take().expect("open").finish()?);
            self.at = self.at.next(self.chunks_size);
            self.rows = 0;
        }
        if self.writer.is_none() {
            let p = self.at.path(&self.base, "parquet");
            let dir = p.parent().expect("chunk folder");
            crate::fsx::create_dir_all(dir)?;
            self.writer = Some(TableWriter::create(&p, self.schema.clone(), 1 << 16)?);
        }
        self.rows += len;
        Ok(self.at)
    }

    fn finish(mut self) -> Result<Vec<Written>> {
        if let Some(w) = self.writer.take() {
            self.written.push(w.finish()?);
        }
        Ok(self.written)
    }
}

/// One camera's video files, rolled between episodes at the size limit.
struct VideoFiles {
    base: PathBuf,
    at: At,
    width: u32,
    height: u32,
    limit: f64,
    chunks_size: u64,
    enc: Option<Encoder>,
    written: Vec<Written>,
    info: Option<Value>,
}

impl VideoFiles {
    /// Where the episode starts: its file and the time of its first frame in it.
    fn start_episode(&mut self, len: u64, o: &VideoOptions) -> Result<(At, f64)> {
        if let Some(e) = &self.enc {
            let per_frame = e.bytes_so_far() as f64 / e.frames.max(1) as f64;
            if e.bytes_so_far() as f64 + per_frame * len as f64 >= self.limit {
                self.close(o)?;
                self.at = self.at.next(self.chunks_size);
            }
        }
        if self.enc.is_none() {
            let p = self.at.path(&self.base, "mp4");
            let dir = p.parent().expect("chunk folder");
            crate::fsx::create_dir_all(dir)?;
            self.enc = Some(Encoder::start(&p, self.width, self.height, FPS, o)?);
        }
        let frames = self.enc.as_ref().expect("open").frames;
        Ok((self.at, frames as f64 / FPS as f64))
    }

    fn close(&mut self, o: &VideoOptions) -> Result<()> {
        if let Some(e) = self.enc.take() {
            let (path, frames) = (e.path().to_path_buf(), e.frames);
            let bytes = e.finish()?;
            if self.info.is_none() {
                self.info = Some(video::probe(&path, o, self.width, self.height, FPS));
            }
            self.written.push(Written {
                path: path.display().to_string(),
                rows: frames,
                bytes,
            });
        }
        Ok(())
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

/// A chunk of one episode's frames as read: state, and the camera frames when videos are on.
struct Chunk {
    episode: usize,
    frames: Vec<Frame>,
    images: Vec<[Vec<u8>; 2]>,
}

/// Frames read per parallel batch (the camera frames of 128 frames are ~17 MB).
const READ_CHUNK: u64 = 128;

/// Read every episode's frames in order on a thread of its own (inflating in parallel on the
/// rayon pool), handing chunks to `f` on this thread.
fn read_episodes(
    s: &Split,
    plan: &Plan,
    images: bool,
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
            for (k, ep) in plan.episodes.iter().enumerate() {
                let rec = &s.episodes[ep.recording];
                let r = if images {
                    let FrameStore::Npz(dir) = &s.store else {
                        unreachable!("checked by write_split")
                    };
                    read_images(&s.tree, dir, ep.first, ep.last, |frames, images| {
                        tx.send(Ok(Chunk {
                            episode: k,
                            frames,
                            images,
                        }))
                        .map_err(|_| stopped())
                    })
                } else if overlapping {
                    cache.frames(s, ep).and_then(|frames| {
                        for c in frames.chunks((READ_CHUNK * 4) as usize) {
                            tx.send(Ok(Chunk {
                                episode: k,
                                frames: c.to_vec(),
                                images: Vec::new(),
                            }))
                            .map_err(|_| stopped())?;
                        }
                        Ok(())
                    })
                } else {
                    s.for_each_chunk_in(rec, ep.first, ep.last, READ_CHUNK * 4, |c| {
                        tx.send(Ok(Chunk {
                            episode: k,
                            frames: c.to_vec(),
                            images: Vec::new(),
                        }))
                        .map_err(|_| stopped())
                    })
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

/// Frames `first..=last` with both cameras, one open and one read of each npz.
fn read_images(
    tree: &crate::source::calvin::Tree,
    dir: &Path,
    first: u64,
    last: u64,
    mut f: impl FnMut(Vec<Frame>, Vec<[Vec<u8>; 2]>) -> Result<()>,
) -> Result<()> {
    let keys: Vec<Key> = npz::STATE
        .iter()
        .copied()
        .chain(CAMERAS.iter().map(|c| c.1))
        .collect();
    let mut start = first;
    while start <= last {
        crate::cancel::check()?;
        let end = (start + READ_CHUNK - 1).min(last);
        let got: Vec<(Frame, [Vec<u8>; 2])> = (start..=end)
            .into_par_iter()
            .map(|i| {
                let p = npz::frame_file(dir, i);
                crate::error::catch(&p, || {
                    let z = tree.npz(dir, i)?;
                    let mut bufs = z.members(&keys)?;
                    let fr = z.frame_from(i, &bufs[..4])?;
                    let mut cams = [Vec::new(), Vec::new()];
                    for (c, (_, key)) in CAMERAS.iter().enumerate() {
                        let buf = std::mem::take(&mut bufs[4 + c]);
                        let r = z.data_in(*key, &buf)?;
                        cams[c] = buf[r].to_vec();
                    }
                    Ok((fr, cams))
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

/// Write one split as a LeRobot dataset into `root`; returns every file written.
pub fn write_split(
    s: &Split,
    o: &Options,
    root: &Path,
    progress: &dyn Fn(u64),
    warn: &dyn Fn(String),
) -> Result<Vec<Written>> {
    let plan = plan_split(s, o, warn)?;
    let mut w = SplitWriter::open(s, o, root, &plan);
    read_episodes(s, &plan, o.video.is_some(), |c| {
        if w.rows.len() == c.episode {
            w.end_episode()?;
            w.start_episode(c.episode)?;
        }
        w.write_data(&c)?;
        w.encode_images(&c)?;
        progress(c.frames.len() as u64);
        Ok(())
    })?;
    w.end_episode()?;
    w.finish()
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

/// One split's dataset as it is written: the data and video files, the episodes so far, and
/// the statistics of the current episode and of the whole split.
struct SplitWriter<'a> {
    s: &'a Split,
    o: &'a Options,
    plan: &'a Plan,
    meta: PathBuf,
    feats: Vec<Feature>,
    schema: SchemaRef,
    data: DataFiles,
    videos: Vec<VideoFiles>,
    rows: Vec<EpisodeRow>,
    /// The dataset's frame index of the next frame.
    index: u64,
    /// The current episode's stored values per non-video column, in row order; at its end
    /// they become its statistics and join `totals`.
    values: Vec<Vec<f64>>,
    totals: Totals,
    /// The current episode's pixel histograms per camera, and the dataset's.
    hist: Vec<stats::Image>,
    all_images: Vec<stats::Image>,
    table: tables::EpisodesTable,
}

impl<'a> SplitWriter<'a> {
    fn open(s: &'a Split, o: &'a Options, root: &Path, plan: &'a Plan) -> SplitWriter<'a> {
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
        let data = DataFiles {
            base: root.join("data"),
            schema: schema.clone(),
            at: At::default(),
            rows: 0,
            max_rows: ((mib(o.data_files_size_in_mb) / row_bytes as f64) as u64).max(1),
            chunks_size: o.chunks_size,
            writer: None,
            written: Vec::new(),
        };
        let videos: Vec<VideoFiles> = match &o.video {
            None => Vec::new(),
            Some(_) => CAMERAS
                .iter()
                .map(|(name, key)| VideoFiles {
                    base: root.join("videos").join(name),
                    at: At::default(),
                    width: key.shape[1] as u32,
                    height: key.shape[0] as u32,
                    limit: mib(o.video_files_size_in_mb),
                    chunks_size: o.chunks_size,
                    enc: None,
                    written: Vec::new(),
                    info: None,
                })
                .collect(),
        };
        let meta = root.join("meta");
        let ncols = feats.iter().map(width).sum();
        SplitWriter {
            s,
            o,
            plan,
            table: tables::EpisodesTable::new(&meta.join("episodes"), &feats, o),
            meta,
            values: vec![Vec::new(); ncols],
            totals: Totals::new(&feats),
            hist: vec![stats::Image::default(); videos.len()],
            all_images: vec![stats::Image::default(); videos.len()],
            rows: Vec::with_capacity(plan.episodes.len()),
            index: 0,
            feats,
            schema,
            data,
            videos,
        }
    }

    /// Episode `e` of the plan begins: its place in the data and video files.
    fn start_episode(&mut self, e: usize) -> Result<()> {
        let ep = &self.plan.episodes[e];
        let rec = &self.s.episodes[ep.recording];
        let at = self.data.start_episode(ep.len())?;
        let mut vids = Vec::new();
        for v in &mut self.videos {
            vids.push(v.start_episode(ep.len(), self.o.video.as_ref().expect("videos"))?);
        }
        self.rows.push(EpisodeRow {
            length: ep.len(),
            tasks: ep
                .tasks()
                .iter()
                .map(|&t| self.plan.tasks[t as usize].clone())
                .collect(),
            data: at,
            from: self.index,
            videos: vids,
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
        self.data.writer.as_mut().expect("open").write(&batch)
    }

    /// A chunk's camera frames into each camera's encoder, and into its pixel histogram.
    fn encode_images(&mut self, c: &Chunk) -> Result<()> {
        for (cam, v) in self.videos.iter_mut().enumerate() {
            let h = c
                .images
                .par_iter()
                .map(|im| {
                    let mut h = stats::Image::default();
                    h.add(&im[cam]);
                    h
                })
                .reduce(stats::Image::default, |mut a, b| {
                    a.absorb(&b);
                    a
                });
            self.hist[cam].absorb(&h);
            let enc = v.enc.as_mut().expect("open");
            for im in &c.images {
                // A signal stops the run within a frame's encoding, not after the queued chunks.
                crate::cancel::check()?;
                enc.push(&im[cam])?;
            }
        }
        Ok(())
    }

    /// Close the data and video files, then the meta folder: episodes, tasks, annotations,
    /// stats.json, info.json and calvin.json.
    fn finish(mut self) -> Result<Vec<Written>> {
        drop(std::mem::take(&mut self.values));
        let (s, o, meta) = (self.s, self.o, self.meta.clone());
        let total = self.totals.finish(&self.feats, &self.all_images);
        let mut written = self.data.finish()?;
        let mut video_info = Vec::new();
        for v in &mut self.videos {
            v.close(o.video.as_ref().expect("videos"))?;
            written.append(&mut v.written);
            video_info.push(v.info.take().unwrap_or(Value::Null));
        }
        written.extend(self.table.finish(&self.feats, &mut self.rows, o)?);
        crate::fsx::create_dir_all(&meta)?;
        written.push(tables::write_tasks(
            &meta.join("tasks.parquet"),
            &self.plan.tasks,
        )?);
        written.push(tables::write_annotations(
            &meta.join("calvin_annotations.parquet"),
            s,
            self.plan,
            &self.rows,
        )?);
        let mut st = serde_json::Map::new();
        for (f, sum) in self.feats.iter().zip(&total) {
            let image = matches!(f.kind, Kind::Video(_));
            st.insert(f.name.to_string(), stats::to_json(sum, image));
        }
        write_json(&meta.join("stats.json"), &Value::Object(st))?;
        let info = info_json(
            s,
            o,
            &self.feats,
            &video_info,
            self.rows.len(),
            self.index,
            self.plan,
        );
        write_json(&meta.join("info.json"), &info)?;
        write_json(&meta.join("calvin.json"), &calvin_json(s, o, self.plan))?;
        for f in ["stats.json", "info.json", "calvin.json"] {
            let p = meta.join(f);
            let bytes = std::fs::metadata(&p).at(&p)?.len();
            written.push(Written {
                path: p.display().to_string(),
                rows: 0,
                bytes,
            });
        }
        Ok(written)
    }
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
                let k = CAMERAS[c].1;
                ("video", json!([k.shape[0], k.shape[1], k.shape[2]]))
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
            keys.extend(CAMERAS.iter().map(|(_, k)| *k));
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
        let w = write_split(s, &opts, &root, &|n| pb.inc(n), &|m| {
            pb.suspend(|| eprintln!("warning: {m}"));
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
                "codebase_version": CODEBASE_VERSION,
                "episodes": self.opts.layout,
                "task_text": self.opts.task_text,
                "action": self.opts.action,
                "videos": self.opts.video,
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
