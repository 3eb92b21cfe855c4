//! `--to rlds`: CALVIN as an RLDS dataset, a TFDS builder directory `OUT/rlds/calvin/1.0.0/` that
//! `tfds.builder_from_directory` loads (OpenVLA, OpenVLA-OFT, Octo-style loaders; docs/rlds.md).
//!
//! TFDS's own code is the spec (tensorflow/datasets `core/`): `features.json` is the
//! FeaturesDict's `to_proto()` as JSON (`FeatureConnector.save_config`), `dataset_info.json` the
//! DatasetInfo proto as JSON, and each split's examples sit in
//! `calvin-<split>.tfrecord-NNNNN-of-MMMMM` files: one `tf.train.Example` per episode with the
//! `steps/...` leaves flattened as TFDS's `ExampleSerializer` flattens a `Dataset` feature (every
//! step's values end to end; images one encoded PNG per step; booleans as int64), framed as
//! TFRecords. Episodes are encoded in parallel, a bounded group at a time (PNG is the cost), and
//! written in order; files roll between episodes at `--rlds-shard-mb`. A sharded run writes its
//! share of each split's episodes and a record for `merge` (`merge.rs`), which renumbers the files
//! and writes the single run's `dataset_info.json` and statistics.

pub mod example;
pub mod merge;
pub mod stats;
pub mod tfrecord;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde_json::{json, Value};

use super::output::Output;
use super::{Feed, Sink, Written};
use crate::error::{Error, IoContext, Result};
use crate::model::{Annotation, Frame, Shard};
use crate::sink::lerobot::episodes::{self, Layout, TaskText};
use crate::source::calvin::npz::{self, Key};
use crate::source::{FrameStore, Split};
use example::Value as F;

pub const TARGET: &str = "rlds";
/// The dataset's name and version: the builder directory `rlds/calvin/1.0.0`.
pub const NAME: &str = "calvin";
pub const VERSION: &str = "1.0.0";
/// What a shard writes beside its files for `merge`.
pub const SHARD_JSON: &str = "calvin_shard.json";
pub const STATISTICS: &str = "dataset_statistics.json";

/// The builder directory below OUT (or below a shard's folder).
pub fn builder_dir(root: &Path) -> PathBuf {
    root.join(TARGET).join(NAME).join(VERSION)
}

/// TFDS's split of a CALVIN split: `train` (training) and `val` (validation), as the public
/// CALVIN builders name them; any other name as it is.
pub fn tfds_split(calvin: &str) -> &str {
    match calvin {
        "training" => "train",
        "validation" => "val",
        other => other,
    }
}

/// TFDS's file name (`naming.DEFAULT_FILENAME_TEMPLATE`, `{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}`).
pub fn file_name(split: &str, index: usize, count: usize) -> String {
    format!("{NAME}-{split}.tfrecord-{index:05}-of-{count:05}")
}

/// The two cameras, their feature names and shapes (height, width, 3).
pub const CAMERAS: [(&str, Key); 2] = [
    ("rgb_static", npz::RGB_STATIC),
    ("rgb_gripper", npz::RGB_GRIPPER),
];

#[derive(Debug, Clone)]
pub struct Options {
    pub layout: Layout,
    pub lang_folder: String,
    /// A split's files roll before the episode that would take one past this many bytes.
    pub shard_bytes: u64,
    pub png: Png,
    pub image_format: ImageFormat,
    /// Recordings layout: a recording is cut into episodes of at most this many steps (0: whole).
    pub max_steps: u64,
}

/// `--rlds-image-format`: how the camera images are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageFormat {
    /// lossless (the default): every pixel the npz's
    Png,
    /// JPEG at quality 95 with 4:2:0 chroma, what TFDS's own `Image(encoding_format="jpeg")`
    /// writes (`tf.image.encode_jpeg`'s defaults): smaller, lossy
    Jpeg,
}

impl ImageFormat {
    fn name(self) -> &'static str {
        match self {
            ImageFormat::Png => "png",
            ImageFormat::Jpeg => "jpeg",
        }
    }
}

/// TFDS's default JPEG quality (`tf.image.encode_jpeg`).
pub const JPEG_QUALITY: u8 = 95;

/// `--rlds-png`: the PNG compression (lossless at every level; only size and speed differ).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Png {
    /// fdeflate, tuned for PNG: ~5x faster to write than balanced, ~15 % larger (docs/BENCHMARKS.md)
    Fast,
    /// zlib-style deflate: about the size TFDS's own encoder (libpng) writes
    Balanced,
    /// slower still, a little smaller
    High,
}

impl From<Png> for png::Compression {
    fn from(p: Png) -> png::Compression {
        match p {
            Png::Fast => png::Compression::Fast,
            Png::Balanced => png::Compression::Balanced,
            Png::High => png::Compression::High,
        }
    }
}

/// One RLDS episode: frames `first..=last` of recording `recording`, and per step the
/// annotation (position in the language folder's list) whose language it carries.
#[derive(Debug, Clone)]
struct Episode {
    recording: usize,
    first: u64,
    last: u64,
    /// The annotation this episode is (annotations layout).
    annotation: Option<usize>,
    /// Runs `(offset, annotation)` of the steps' language, from each offset on.
    language: Vec<(u64, Option<usize>)>,
}

impl Episode {
    fn len(&self) -> u64 {
        self.last - self.first + 1
    }

    fn language_at(&self, offset: u64) -> Option<usize> {
        let k = self.language.partition_point(|r| r.0 <= offset);
        self.language[k.max(1) - 1].1
    }
}

/// The split's episodes: the LeRobot export's (`lerobot::episodes::plan`, the same frames), with
/// each step's annotation; recordings take the language of the latest-starting annotation that
/// covers a step (LeRobot's rule), none where no annotation does.
fn plan(s: &Split, o: &Options) -> Result<(Vec<Episode>, Vec<Annotation>, Vec<usize>)> {
    // (LeRobot's planner names its own flag in its errors)
    let p =
        episodes::plan(s, &o.lang_folder, o.layout, TaskText::Instruction).map_err(|mut e| {
            e.detail = e.detail.replace("--lerobot-episodes", "--rlds-episodes");
            e
        })?;
    let pos: BTreeMap<usize, usize> = p
        .annotations
        .iter()
        .enumerate()
        .map(|(k, a)| (a.index, k))
        .collect();
    // A recording longer than --rlds-max-steps is cut into consecutive episodes of at most that
    // many steps: one episode is one tf.train.Example, which protobuf caps at 2 GB.
    let max = match o.max_steps {
        0 => u64::MAX,
        n => n,
    };
    let pieces = p.episodes.iter().flat_map(|e| {
        let cut = if e.annotation.is_some() {
            u64::MAX
        } else {
            max
        };
        let n = (e.last - e.first) / cut.max(1) + 1;
        (0..n).map(move |k| {
            let first = e.first + k * cut;
            (e, first, (first.saturating_add(cut - 1)).min(e.last))
        })
    });
    let eps = pieces
        .map(|(e, first, last)| {
            let e = &episodes::Episode {
                first,
                last,
                ..e.clone()
            };
            let annotation = e.annotation.and_then(|i| pos.get(&i).copied());
            let language = match annotation {
                Some(k) => vec![(0, Some(k))],
                None => {
                    let mut own: Vec<usize> = (0..p.annotations.len())
                        .filter(|&k| p.annotations[k].episode == Some(e.recording))
                        .collect();
                    own.sort_by_key(|&k| (p.annotations[k].start, p.annotations[k].index));
                    let mut by: Vec<Option<usize>> = vec![None; e.len() as usize];
                    for k in own {
                        let a = &p.annotations[k];
                        for f in a.start.max(e.first)..a.end.min(e.last + 1) {
                            by[(f - e.first) as usize] = Some(k);
                        }
                    }
                    let mut runs: Vec<(u64, Option<usize>)> = Vec::new();
                    for (i, a) in by.into_iter().enumerate() {
                        if runs.last().is_none_or(|r| r.1 != a) {
                            runs.push((i as u64, a));
                        }
                    }
                    runs
                }
            };
            Episode {
                recording: e.recording,
                first: e.first,
                last: e.last,
                annotation,
                language,
            }
        })
        .collect();
    Ok((eps, p.annotations, p.unannotated))
}

/// One split as written by this run.
#[derive(Debug, Clone, Default)]
struct Done {
    /// Examples per file, in file order.
    shard_lengths: Vec<u64>,
    /// Bytes of all files.
    num_bytes: u64,
    steps: u64,
}

pub struct RldsSink {
    pub opts: Options,
    /// Width of the language embeddings, if the language folder has them.
    emb_dim: Option<usize>,
    shard: Option<Shard>,
    /// By TFDS split name, in split order.
    done: Vec<(String, Done)>,
    totals: stats::Totals,
}

impl RldsSink {
    pub fn new(opts: Options) -> RldsSink {
        RldsSink {
            opts,
            emb_dim: None,
            shard: None,
            done: Vec::new(),
            totals: stats::Totals::new(),
        }
    }
}

/// Episodes encoded at once hold at most this many steps (one episode if longer): ~100 kB of
/// PNG and ~140 kB of decoded frame a step, so a group is bounded by ~130 MB.
const GROUP_STEPS: u64 = 512;

impl Sink for RldsSink {
    fn target(&self) -> &'static str {
        TARGET
    }

    fn keys(&self) -> Vec<Key> {
        let mut k = npz::STATE.to_vec();
        k.extend(CAMERAS.iter().map(|c| c.1));
        k
    }

    fn check(&mut self, splits: &[&Split]) -> Result<()> {
        let mut dims = std::collections::BTreeSet::new();
        for s in splits {
            if !matches!(s.store, FrameStore::Npz(_)) {
                return Err(Error::new(
                    &s.dir,
                    "holds no camera frames (our MCAP or Parquet): --to rlds encodes CALVIN's npz images; convert the npz folder or zip",
                ));
            }
            if let Some(l) = s.lang_folder(&self.opts.lang_folder) {
                dims.insert(l.emb_dim);
            }
        }
        if dims.len() > 1 {
            return Err(Error::msg(format!(
                "the splits' {} folders disagree on the language embedding width ({dims:?}): one RLDS feature cannot hold both",
                self.opts.lang_folder
            )));
        }
        self.emb_dim = dims.into_iter().next().flatten();
        Ok(())
    }

    fn split(&mut self, feed: &dyn Feed, out: &Output) -> Result<Vec<Written>> {
        // Name files where they will be (OUT/...), not in the staging folder that is about to go.
        self.write_split(feed, out).map_err(|mut e| {
            if let Some(rel) = e.path.as_ref().and_then(|p| p.strip_prefix(out.dir()).ok()) {
                e.path = Some(out.final_dir().join(rel));
            }
            e
        })
    }

    fn finish(&mut self, _splits: &[&Split], out: &Output) -> Result<Vec<Written>> {
        let root = builder_dir(out.dir());
        crate::fsx::create_dir_all(&root)?;
        let mut written = Vec::new();
        let features = root.join("features.json");
        crate::sink::write_text(
            &features,
            &tfds_json(&features_json(self.emb_dim, self.opts.image_format)),
        )?;
        written.push(Written::of(&features, 0)?);
        if self.shard.is_some() {
            let (rec, values) = self.totals.shard_record(&root.join(stats::SHARD_VALUES))?;
            let p = root.join(SHARD_JSON);
            let splits: Vec<Value> = self
                .done
                .iter()
                .map(|(name, d)| json!({"name": name, "shardLengths": d.shard_lengths, "numBytes": d.num_bytes}))
                .collect();
            crate::sink::write_json(&p, &json!({"splits": splits, "statistics": rec}))?;
            written.push(values);
            written.push(Written::of(&p, 0)?);
        } else {
            let splits: Vec<(String, Vec<u64>, u64)> = self
                .done
                .iter()
                .map(|(n, d)| (n.clone(), d.shard_lengths.clone(), d.num_bytes))
                .collect();
            written.extend(write_info(&root, &splits, &mut self.totals)?);
        }
        Ok(written)
    }

    fn manifest(&self) -> Option<(&'static str, Value)> {
        Some((
            TARGET,
            json!({
                "builder_dir": format!("{TARGET}/{NAME}/{VERSION}"),
                "episodes": self.opts.layout,
                "image_format": self.opts.image_format,
                "max_steps": self.opts.max_steps,
                "png": self.opts.png,
                "lang_folder": self.opts.lang_folder,
                "language_embedding": self.emb_dim,
                "splits": self.done.iter().map(|(n, d)| (n.clone(), json!({"episodes": d.shard_lengths.iter().sum::<u64>(), "steps": d.steps, "files": d.shard_lengths.len()}))).collect::<serde_json::Map<_, _>>(),
            }),
        ))
    }
}

impl RldsSink {
    /// One split's share of episodes into its TFRecord files (`Sink::split`).
    fn write_split(&mut self, feed: &dyn Feed, out: &Output) -> Result<Vec<Written>> {
        let s = feed.split();
        let FrameStore::Npz(dir) = &s.store else {
            unreachable!("checked")
        };
        let (eps, anns, unannotated) = plan(s, &self.opts)?;
        if !unannotated.is_empty() {
            let frames: u64 = unannotated.iter().map(|&i| s.episodes[i].len()).sum();
            eprintln!(
                "warning: {}: {} of {} recordings ({frames} frames) have no language annotation and are left out of the annotations layout (--rlds-episodes recordings keeps every frame)",
                s.name,
                unannotated.len(),
                s.episodes.len()
            );
        }
        self.shard = feed.shard();
        let lengths: Vec<u64> = eps.iter().map(Episode::len).collect();
        let (e0, e1) = match self.shard {
            Some(sh) => crate::sink::lerobot::segments::share(&lengths, sh),
            None => (0, eps.len()),
        };
        let root = builder_dir(out.dir());
        crate::fsx::create_dir_all(&root)?;
        let split = tfds_split(&s.name).to_string();
        let bar = feed.bar(lengths[e0..e1].iter().sum(), "rlds steps");
        let ctx = Ctx {
            s,
            dir,
            anns: &anns,
            emb_dim: self.emb_dim,
            layout: self.opts.layout,
            png: self.opts.png,
            format: self.opts.image_format,
        };
        // The open file, and the closed ones under their temporary names.
        let mut open: Option<tfrecord::Writer> = None;
        let mut closed: Vec<(PathBuf, u64, u64)> = Vec::new();
        let mut done = Done::default();
        let mut k = e0;
        while k < e1 {
            // the next group: episodes up to GROUP_STEPS steps (at least one)
            let mut end = k + 1;
            let mut steps = lengths[k];
            while end < e1 && steps + lengths[end] <= GROUP_STEPS {
                steps += lengths[end];
                end += 1;
            }
            let encoded: Vec<Encoded> = eps[k..end]
                .par_iter()
                .map(|e| ctx.encode(e))
                .collect::<Result<_>>()?;
            for e in encoded {
                let framed = e.example.len() as u64 + 16;
                if open
                    .as_ref()
                    .is_some_and(|w| w.bytes + framed > self.opts.shard_bytes)
                {
                    closed.push(open.take().expect("open").close()?);
                }
                if open.is_none() {
                    let n = closed.len();
                    open = Some(tfrecord::Writer::create(
                        &root.join(file_name(&split, n, 0)),
                    )?);
                }
                open.as_mut().expect("open").push(&e.example)?;
                self.totals.episode(&e.action, &e.state);
                done.steps += e.steps;
                bar.inc(e.steps);
            }
            k = end;
        }
        if let Some(w) = open {
            closed.push(w.close()?);
        }
        bar.finish_and_clear();
        // The files' names are known once they are counted.
        let count = closed.len();
        let mut written = Vec::with_capacity(count);
        for (i, (tmp, records, bytes)) in closed.into_iter().enumerate() {
            let path = root.join(file_name(&split, i, count));
            std::fs::rename(&tmp, &path).at(&path)?;
            done.shard_lengths.push(records);
            done.num_bytes += bytes;
            written.push(Written::of(&path, records)?);
        }
        self.done.push((split, done));
        Ok(written)
    }
}

/// `dataset_info.json` and `dataset_statistics.json` of the splits' files (a single run's, or
/// the merged shards').
pub fn write_info(
    root: &Path,
    splits: &[(String, Vec<u64>, u64)],
    totals: &mut stats::Totals,
) -> Result<Vec<Written>> {
    let info = root.join("dataset_info.json");
    crate::sink::write_text(&info, &tfds_json(&dataset_info(splits)))?;
    let st = root.join(STATISTICS);
    crate::sink::write_json(&st, &totals.to_json())?;
    Ok(vec![Written::of(&info, 0)?, Written::of(&st, 0)?])
}

/// JSON as TFDS writes its metadata (`json.dumps(..., indent=4, sort_keys=True)`).
fn tfds_json(v: &Value) -> String {
    fn sorted(v: &Value) -> Value {
        match v {
            Value::Object(m) => {
                let mut keys: Vec<&String> = m.keys().collect();
                keys.sort();
                Value::Object(
                    keys.into_iter()
                        .map(|k| (k.clone(), sorted(&m[k])))
                        .collect(),
                )
            }
            Value::Array(a) => Value::Array(a.iter().map(sorted).collect()),
            other => other.clone(),
        }
    }
    use serde::Serialize;
    let mut buf = Vec::new();
    let mut ser = serde_json::Serializer::with_formatter(
        &mut buf,
        serde_json::ser::PrettyFormatter::with_indent(b"    "),
    );
    sorted(v).serialize(&mut ser).expect("json");
    String::from_utf8(buf).expect("utf-8")
}

/// The DatasetInfo proto as TFDS writes it (int64 fields as strings, proto3 JSON).
fn dataset_info(splits: &[(String, Vec<u64>, u64)]) -> Value {
    json!({
        "name": NAME,
        "version": VERSION,
        "description": "CALVIN (Mees et al., 2022) as RLDS episodes, written by calvin-tool convert --to rlds (docs/rlds.md).",
        "citation": "@article{mees2022calvin, title={CALVIN: A Benchmark for Language-Conditioned Policy Learning for Long-Horizon Robot Manipulation Tasks}, author={Oier Mees and Lukas Hermann and Erick Rosete-Beas and Wolfram Burgard}, journal={IEEE Robotics and Automation Letters (RA-L)}, volume={7}, number={3}, pages={7327-7334}, year={2022}}",
        "location": {"urls": ["http://calvin.cs.uni-freiburg.de/"]},
        "fileFormat": "tfrecord",
        "moduleName": "calvin_tool.rlds",
        "releaseNotes": {VERSION: "Written by calvin-tool convert --to rlds."},
        "splits": splits.iter().map(|(name, lengths, bytes)| json!({
            "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
            "name": name,
            "numBytes": bytes.to_string(),
            "shardLengths": lengths.iter().map(|n| n.to_string()).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
    })
}

/// One leaf of the features: its TFDS class and proto content.
fn tensor(class: &str, shape: &[u64], dtype: &str, doc: &str) -> Value {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape = if dims.is_empty() {
        json!({})
    } else {
        json!({ "dimensions": dims })
    };
    json!({
        "pythonClassName": format!("tensorflow_datasets.core.features.{class}"),
        "tensor": {"shape": shape, "dtype": dtype, "encoding": "none"},
        "description": doc,
    })
}

fn scalar(dtype: &str, doc: &str) -> Value {
    tensor("scalar.Scalar", &[], dtype, doc)
}

fn vector(n: u64, doc: &str) -> Value {
    tensor("tensor_feature.Tensor", &[n], "float32", doc)
}

fn text(doc: &str) -> Value {
    json!({"pythonClassName": "tensorflow_datasets.core.features.text_feature.Text", "text": {}, "description": doc})
}

fn image(key: Key, format: ImageFormat, doc: &str) -> Value {
    json!({
        "pythonClassName": "tensorflow_datasets.core.features.image_feature.Image",
        "image": {"shape": {"dimensions": key.shape.iter().map(|d| d.to_string()).collect::<Vec<_>>()}, "dtype": "uint8", "encodingFormat": format.name()},
        "description": doc,
    })
}

fn dict(features: Vec<(&str, Value)>) -> Value {
    let m: serde_json::Map<String, Value> = features
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
    json!({
        "pythonClassName": "tensorflow_datasets.core.features.features_dict.FeaturesDict",
        "featuresDict": {"features": m},
    })
}

/// `features.json`: the one list of the dataset's features (docs/rlds.md names each).
fn features_json(emb_dim: Option<usize>, format: ImageFormat) -> Value {
    let how = match format {
        ImageFormat::Png => "lossless PNG",
        ImageFormat::Jpeg => "JPEG quality 95 (lossy)",
    };
    let mut steps = vec![
        (
            "observation",
            dict(vec![
                ("rgb_static", image(CAMERAS[0].1, format, &format!("Static camera RGB (CALVIN rgb_static), {how}."))),
                ("rgb_gripper", image(CAMERAS[1].1, format, &format!("Gripper camera RGB (CALVIN rgb_gripper), {how}."))),
                ("state", vector(15, "CALVIN robot_obs: TCP position (3), TCP orientation euler (3), gripper opening width (1), joint angles (7), gripper action (1).")),
                ("scene_obs", vector(24, "CALVIN scene_obs as stored: sliding door, drawer, button, switch, lightbulb, green light (6), then 3 blocks x (position 3, euler 3) in the scene's own slot order.")),
            ]),
        ),
        ("action", vector(7, "CALVIN rel_actions: relative TCP position (3) and euler (3), scaled and clipped to [-1, 1], gripper (-1 close, 1 open).")),
        ("abs_action", vector(7, "CALVIN actions: absolute target TCP position (3), euler (3), gripper (-1 close, 1 open).")),
        ("language_instruction", text("The annotator's instruction of the step's language annotation; empty where none covers it (recordings layout).")),
        ("reward", scalar("float32", "1.0 at the last step of an annotation episode, else 0.")),
        ("discount", scalar("float32", "Always 1.0.")),
        ("is_first", scalar("bool", "True on the first step of the episode.")),
        ("is_last", scalar("bool", "True on the last step of the episode.")),
        ("is_terminal", scalar("bool", "True on the last step of an annotation episode (the task is done); never for recordings.")),
    ];
    if let Some(d) = emb_dim {
        steps.insert(
            4,
            ("language_embedding", vector(d as u64, "The language annotation's sentence embedding (auto_lang_ann language.emb); zeros where none covers the step.")),
        );
    }
    let meta = dict(vec![
        ("split", text("CALVIN split: training or validation.")),
        ("scene", text("CALVIN scene: A, B, C or D.")),
        (
            "task",
            text("CALVIN task name of the annotation (annotations layout); empty for recordings."),
        ),
        (
            "first_frame",
            scalar(
                "int64",
                "CALVIN frame id (episode_XXXXXXX.npz) of the first step.",
            ),
        ),
        (
            "last_frame",
            scalar("int64", "CALVIN frame id of the last step."),
        ),
        (
            "annotation",
            scalar(
                "int64",
                "Position of the annotation in auto_lang_ann.npy; -1 for recordings.",
            ),
        ),
    ]);
    dict(vec![
        (
            "steps",
            json!({
                "pythonClassName": "tensorflow_datasets.core.features.dataset_feature.Dataset",
                "sequence": {"feature": dict(steps), "length": "-1"},
            }),
        ),
        ("episode_metadata", meta),
    ])
}

/// What encoding needs of the split.
struct Ctx<'a> {
    s: &'a Split,
    dir: &'a Path,
    anns: &'a [Annotation],
    emb_dim: Option<usize>,
    layout: Layout,
    png: Png,
    format: ImageFormat,
}

/// An episode's example and the values its statistics take.
struct Encoded {
    example: Vec<u8>,
    steps: u64,
    action: Vec<f32>,
    state: Vec<f32>,
}

/// A camera frame as PNG (RGB8; the filter and deflate the png crate pairs with `--rlds-png`'s level).
fn png(key: Key, rgb: &[u8], level: Png, frame: &Path) -> Result<Vec<u8>> {
    let (h, w) = (key.shape[0] as u32, key.shape[1] as u32);
    if rgb.len() != (h * w * 3) as usize {
        return Err(Error::new(
            frame,
            format!("{}: {} bytes, not a {h}x{w}x3 image", key.name, rgb.len()),
        ));
    }
    let mut out = Vec::with_capacity(rgb.len() / 2);
    let mut enc = png::Encoder::new(&mut out, w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(level.into());
    let err = |e: png::EncodingError| Error::new(frame, format!("PNG encoding: {e}"));
    let mut wr = enc.write_header().map_err(err)?;
    wr.write_image_data(rgb).map_err(err)?;
    wr.finish().map_err(err)?;
    Ok(out)
}

/// A camera frame as JPEG (RGB, quality 95, 4:2:0).
fn jpeg(key: Key, rgb: &[u8], frame: &Path) -> Result<Vec<u8>> {
    let (h, w) = (key.shape[0] as u16, key.shape[1] as u16);
    let mut out = Vec::with_capacity(rgb.len() / 8);
    let mut enc = jpeg_encoder::Encoder::new(&mut out, JPEG_QUALITY);
    enc.set_sampling_factor(jpeg_encoder::SamplingFactor::F_2_2);
    enc.encode(rgb, w, h, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| Error::new(frame, format!("JPEG encoding: {e}")))?;
    Ok(out)
}

impl Ctx<'_> {
    fn image(&self, key: Key, rgb: &[u8], frame: &Path) -> Result<Vec<u8>> {
        match self.format {
            ImageFormat::Png => png(key, rgb, self.png, frame),
            ImageFormat::Jpeg => {
                let (h, w) = (key.shape[0] as usize, key.shape[1] as usize);
                if rgb.len() != h * w * 3 {
                    return Err(Error::new(
                        frame,
                        format!("{}: {} bytes, not a {h}x{w}x3 image", key.name, rgb.len()),
                    ));
                }
                jpeg(key, rgb, frame)
            }
        }
    }

    fn encode(&self, e: &Episode) -> Result<Encoded> {
        let n = e.len() as usize;
        let mut frames: Vec<Frame> = Vec::with_capacity(n);
        let mut images: [Vec<Vec<u8>>; 2] = [Vec::with_capacity(n), Vec::with_capacity(n)];
        crate::sink::lerobot::read_images(
            &self.s.tree,
            self.dir,
            e.first,
            e.last,
            &CAMERAS,
            |fr, ims| {
                let pngs: Vec<[Vec<u8>; 2]> = fr
                    .par_iter()
                    .zip(ims.into_par_iter())
                    .map(|(f, im)| {
                        let p = npz::frame_file(self.dir, f.frame);
                        Ok([
                            self.image(CAMERAS[0].1, &im[0], &p)?,
                            self.image(CAMERAS[1].1, &im[1], &p)?,
                        ])
                    })
                    .collect::<Result<_>>()?;
                for [a, b] in pngs {
                    images[0].push(a);
                    images[1].push(b);
                }
                frames.extend(fr);
                Ok(())
            },
        )?;
        let f32s = |get: &dyn Fn(&Frame) -> &[f64]| -> Vec<f32> {
            frames
                .iter()
                .flat_map(|f| get(f).iter().map(|&x| x as f32))
                .collect()
        };
        let state = f32s(&|f| &f.robot_obs);
        let action = f32s(&|f| &f.rel_actions);
        let last = n - 1;
        let terminal = self.layout == Layout::Annotations;
        let flag = |at: &dyn Fn(usize) -> bool| F::Int((0..n).map(|i| at(i) as i64).collect());
        let lang: Vec<Option<&Annotation>> = (0..n as u64)
            .map(|i| e.language_at(i).map(|k| &self.anns[k]))
            .collect();
        let rec = &self.s.episodes[e.recording];
        let ann = e.annotation.map(|k| &self.anns[k]);
        let [rgb_static, rgb_gripper] = images;
        let mut feats: Vec<(String, F)> = vec![
            ("steps/observation/rgb_static".into(), F::Bytes(rgb_static)),
            (
                "steps/observation/rgb_gripper".into(),
                F::Bytes(rgb_gripper),
            ),
            ("steps/observation/state".into(), F::Float(state.clone())),
            (
                "steps/observation/scene_obs".into(),
                F::Float(f32s(&|f| &f.scene_obs)),
            ),
            ("steps/action".into(), F::Float(action.clone())),
            ("steps/abs_action".into(), F::Float(f32s(&|f| &f.actions))),
            (
                "steps/language_instruction".into(),
                F::Bytes(
                    lang.iter()
                        .map(|a| a.map_or(Vec::new(), |a| a.instruction.as_bytes().to_vec()))
                        .collect(),
                ),
            ),
            (
                "steps/reward".into(),
                F::Float(
                    (0..n)
                        .map(|i| if terminal && i == last { 1.0 } else { 0.0 })
                        .collect(),
                ),
            ),
            ("steps/discount".into(), F::Float(vec![1.0; n])),
            ("steps/is_first".into(), flag(&|i| i == 0)),
            ("steps/is_last".into(), flag(&|i| i == last)),
            ("steps/is_terminal".into(), flag(&|i| terminal && i == last)),
            (
                "episode_metadata/split".into(),
                F::Bytes(vec![self.s.name.as_bytes().to_vec()]),
            ),
            (
                "episode_metadata/scene".into(),
                F::Bytes(vec![rec.scene.letter().as_bytes().to_vec()]),
            ),
            (
                "episode_metadata/task".into(),
                F::Bytes(vec![ann.map_or(Vec::new(), |a| a.task.as_bytes().to_vec())]),
            ),
            (
                "episode_metadata/first_frame".into(),
                F::Int(vec![e.first as i64]),
            ),
            (
                "episode_metadata/last_frame".into(),
                F::Int(vec![e.last as i64]),
            ),
            (
                "episode_metadata/annotation".into(),
                F::Int(vec![ann.map_or(-1, |a| a.index as i64)]),
            ),
        ];
        if let Some(d) = self.emb_dim {
            let mut v = Vec::with_capacity(n * d);
            for a in &lang {
                match a.and_then(|a| a.embedding.as_ref()) {
                    Some(emb) if emb.len() == d => v.extend_from_slice(emb),
                    Some(emb) => {
                        return Err(Error::new(
                            self.s
                                .dir
                                .join(&a.expect("some").lang_folder)
                                .join("auto_lang_ann.npy"),
                            format!(
                                "annotation {} has a {}-wide embedding, not {d}",
                                a.expect("some").index,
                                emb.len()
                            ),
                        ))
                    }
                    None => v.extend(std::iter::repeat_n(0.0f32, d)),
                }
            }
            feats.push(("steps/language_embedding".into(), F::Float(v)));
        }
        Ok(Encoded {
            example: example::encode(&mut feats),
            steps: n as u64,
            action,
            state,
        })
    }
}
