//! MCAP recordings for Foxglove and Rerun, and as calvin-tool's interchange format.
//!
//! One file per CALVIN recording (or per slice of `--mcap-max-frames`). Written with the `mcap`
//! crate: zstd chunks, full summary and indexes, `finish()` called and checked, under a temporary
//! name renamed when complete. Everything needed to rebuild the frame model is in the file:
//! a `calvin.recording` Metadata record (split, scene, episode, ranges), `calvin.annotations`
//! (every annotation starting in the file, embeddings included), the four state vectors as
//! `sensor_msgs/msg/JointState`, and the split's task embeddings as an attachment. Metadata and
//! attachments come first, so a reader learns the layout without inflating a chunk.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use foxglove::messages::{
    CameraCalibration, FrameTransform, FrameTransforms, Log, PointCloud, Quaternion, RawImage,
    SceneUpdate, Timestamp, Vector3, VoxelGrid,
};
use foxglove::Encode;
use serde_json::json;

use super::{temp_name, Written};
use crate::derive::pose::quat_from_euler;
use crate::error::{Error, IoContext, Result};
use crate::model::{Annotation, BlockOrder, Episode, Frame, Scene, COLOURS};
use crate::msg::{cdr, scene as s3d, topics};
use crate::schema;
use crate::source::calvin::npz::{self, Key};
use crate::source::calvin::Tree;
use crate::source::{FrameStore, Split, TaskEmbedding};

/// Nominal time of a frame in ns: CALVIN stores no clock; frames are 30 Hz.
pub fn frame_ns(frame: u64) -> u64 {
    frame * 100_000_000 / 3
}

/// Which camera data goes into the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Images {
    /// rgb_static, rgb_gripper as RawImage rgb8; depth_static, depth_gripper as RawImage 32FC1
    Raw,
    /// state only
    None,
}

/// MCAP chunk compression (`--mcap-compression`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Compression {
    /// zstd (the default; `--mcap-zstd-level`)
    Zstd,
    /// lz4: faster to write, larger, and slower to read
    Lz4,
    /// uncompressed chunks
    None,
}

#[derive(Debug, Clone)]
pub struct Options {
    pub images: Images,
    pub compression: Compression,
    /// zstd level (0 = zstd's default, 3)
    pub zstd_level: u32,
    pub tactile: bool,
    pub block_order: BlockOrder,
    pub lang_folder: String,
    pub source: String,
}

fn ts(ns: u64) -> Option<Timestamp> {
    Some(Timestamp::new(
        (ns / 1_000_000_000) as u32,
        (ns % 1_000_000_000) as u32,
    ))
}

fn pb<T: Encode>(m: &T) -> Vec<u8> {
    let mut v = Vec::with_capacity(m.encoded_len().unwrap_or(64));
    m.encode(&mut v).expect("a Vec grows");
    v
}

fn transform(ns: u64, child: &str, p: &[f64]) -> FrameTransform {
    let q = quat_from_euler(p[3], p[4], p[5]);
    FrameTransform {
        timestamp: ts(ns),
        parent_frame_id: "world".into(),
        child_frame_id: child.into(),
        translation: Some(Vector3 {
            x: p[0],
            y: p[1],
            z: p[2],
        }),
        rotation: Some(Quaternion {
            x: q[0],
            y: q[1],
            z: q[2],
            w: q[3],
        }),
    }
}

/// Channels in the order they are registered; messages name them by index.
struct Channels {
    ids: Vec<u16>,
}

#[derive(Clone, Copy)]
enum Ch {
    RobotObs = 0,
    SceneObs,
    Actions,
    RelActions,
    Tf,
    BlockRed,
    BlockBlue,
    BlockPink,
    BlockCubes,
    TcpMarker,
    TcpPath,
    StaticCalibration,
    GripperCalibration,
    Language,
    Annotation,
    RgbStatic,
    RgbGripper,
    DepthStatic,
    DepthGripper,
    TactileRgb0,
    TactileRgb1,
    TactileDepth0,
    TactileDepth1,
}

const IMAGE_TOPICS: [(&str, Ch); 8] = [
    ("/rgb_static", Ch::RgbStatic),
    ("/rgb_gripper", Ch::RgbGripper),
    ("/depth_static", Ch::DepthStatic),
    ("/depth_gripper", Ch::DepthGripper),
    ("/tactile/rgb_0", Ch::TactileRgb0),
    ("/tactile/rgb_1", Ch::TactileRgb1),
    ("/tactile/depth_0", Ch::TactileDepth0),
    ("/tactile/depth_1", Ch::TactileDepth1),
];

fn register<W: std::io::Write + std::io::Seek>(
    w: &mut mcap::Writer<W>,
    opts: &Options,
) -> mcap::McapResult<Channels> {
    let js = w.add_schema(
        topics::JOINT_STATE,
        "ros2msg",
        topics::joint_state_schema().as_bytes(),
    )?;
    let ann = w.add_schema(
        topics::ANNOTATION_TYPE,
        "ros2msg",
        topics::annotation_schema().as_bytes(),
    )?;
    let proto = |w: &mut mcap::Writer<W>, s: Option<foxglove::Schema>| -> mcap::McapResult<u16> {
        let s = s.expect("foxglove messages have schemas");
        w.add_schema(&s.name, &s.encoding, &s.data)
    };
    let tf = proto(w, FrameTransforms::get_schema())?;
    let voxels = proto(w, VoxelGrid::get_schema())?;
    let cubes = proto(w, SceneUpdate::get_schema())?;
    let cloud = proto(w, PointCloud::get_schema())?;
    let calib = proto(w, CameraCalibration::get_schema())?;
    let log = proto(w, Log::get_schema())?;
    let raw = proto(w, RawImage::get_schema())?;
    let ros_image = w.add_schema(topics::IMAGE, "ros2msg", topics::image_schema().as_bytes())?;
    let none = BTreeMap::new();
    let mut ids = vec![
        w.add_channel(js, topics::ROBOT_OBS, "cdr", &none)?,
        w.add_channel(
            js,
            topics::SCENE_OBS,
            "cdr",
            &BTreeMap::from([(
                "block_order".into(),
                format!("{:?}", opts.block_order).to_lowercase(),
            )]),
        )?,
        w.add_channel(js, topics::ACTIONS, "cdr", &none)?,
        w.add_channel(js, topics::REL_ACTIONS, "cdr", &none)?,
        w.add_channel(tf, topics::TF, "protobuf", &none)?,
        w.add_channel(voxels, s3d::BLOCK_TOPICS[0], "protobuf", &none)?,
        w.add_channel(voxels, s3d::BLOCK_TOPICS[1], "protobuf", &none)?,
        w.add_channel(voxels, s3d::BLOCK_TOPICS[2], "protobuf", &none)?,
        w.add_channel(cubes, s3d::BLOCK_CUBES, "protobuf", &none)?,
        w.add_channel(cloud, s3d::TCP_MARKER, "protobuf", &none)?,
        w.add_channel(cloud, s3d::TCP_PATH, "protobuf", &none)?,
        w.add_channel(calib, s3d::STATIC_CALIBRATION, "protobuf", &none)?,
        w.add_channel(calib, s3d::GRIPPER_CALIBRATION, "protobuf", &none)?,
        w.add_channel(log, topics::LANGUAGE, "protobuf", &none)?,
        w.add_channel(ann, topics::ANNOTATION, "cdr", &none)?,
    ];
    for (i, (topic, ch)) in IMAGE_TOPICS.iter().enumerate() {
        let wanted = opts.images == Images::Raw && (i < 4 || opts.tactile);
        let depth = matches!(ch, Ch::DepthStatic | Ch::DepthGripper);
        ids.push(match (wanted, depth) {
            (false, _) => u16::MAX,
            // ROS 2 Image for the camera depth: Rerun draws it as depth (a DepthImage under the
            // camera's pinhole), which it does not for a 32FC1 RawImage; Foxglove reads both.
            (true, true) => w.add_channel(ros_image, topic, "cdr", &none)?,
            (true, false) => w.add_channel(raw, topic, "protobuf", &none)?,
        });
    }
    Ok(Channels { ids })
}

/// An encoded message: bytes `buf[start..]` (images are encoded in place, see [`image_message`]).
type Msg = (Ch, Vec<u8>, usize);

/// How an image message is encoded: foxglove `RawImage` (protobuf), or ROS 2
/// `sensor_msgs/msg/Image` (CDR; the depth cameras, which Rerun then draws as depth).
#[derive(Clone, Copy, PartialEq)]
enum Wire {
    Raw,
    Ros,
}

/// An image message built around its pixels without copying them: `buf[data]` holds the pixels
/// (after an npy header, or a reserved prefix); every other field is encoded just before them
/// (for protobuf by the foxglove schema's encoder, then the `data` field's tag and length, since
/// protobuf fields may come in any order; for CDR everything up to the `data` length). Returns the
/// buffer and where the message starts in it.
#[allow(clippy::too_many_arguments)]
fn image_message(
    wire: Wire,
    ns: u64,
    frame_id: &str,
    h: u32,
    w: u32,
    encoding: &str,
    bytes_per_px: u32,
    mut buf: Vec<u8>,
    data: std::ops::Range<usize>,
) -> (Vec<u8>, usize) {
    let step = w * bytes_per_px;
    let mut hb = match wire {
        Wire::Ros => cdr::image_head(ns, frame_id, h, w, encoding, step, data.len()),
        Wire::Raw => {
            let head = RawImage {
                timestamp: ts(ns),
                frame_id: frame_id.into(),
                width: w,
                height: h,
                encoding: encoding.into(),
                step,
                data: Default::default(),
            };
            let mut hb = Vec::with_capacity(head.encoded_len().unwrap_or(64) + 11);
            head.encode(&mut hb).expect("a Vec grows");
            hb.push(6 << 3 | 2); // field 6, length-delimited
            let mut n = data.len() as u64;
            while n >= 0x80 {
                hb.push(n as u8 | 0x80);
                n >>= 7;
            }
            hb.push(n as u8);
            hb
        }
    };
    buf.truncate(data.end);
    if hb.len() <= data.start {
        let start = data.start - hb.len();
        buf[start..data.start].copy_from_slice(&hb);
        (buf, start)
    } else {
        // Not reached for CALVIN's members (npy headers are 128 bytes, ours ~50): copy.
        hb.extend_from_slice(&buf[data]);
        (hb, 0)
    }
}

/// Room left before split tactile planes for their message header.
const PREFIX: usize = 96;

/// Split a (H, W, 2C) tactile array into its two sensors' (H, W, C) planes, each after PREFIX
/// bytes of room for [`image_message`].
fn split_channels(data: &[u8], h: usize, w: usize, item: usize, c: usize) -> [Vec<u8>; 2] {
    let px = c * item;
    let mut a = vec![0u8; PREFIX + h * w * px];
    let mut b = vec![0u8; PREFIX + h * w * px];
    for ((p, x), y) in data
        .chunks_exact(2 * px)
        .zip(a[PREFIX..].chunks_exact_mut(px))
        .zip(b[PREFIX..].chunks_exact_mut(px))
    {
        x.copy_from_slice(&p[..px]);
        y.copy_from_slice(&p[px..]);
    }
    [a, b]
}

/// Cameras as RawImage: (channel, npz key, frame id, encoding, bytes per pixel).
const CAMERAS: [(Ch, Key, &str, &str, u32); 4] = [
    (Ch::RgbStatic, npz::RGB_STATIC, "static_camera", "rgb8", 3),
    (
        Ch::RgbGripper,
        npz::RGB_GRIPPER,
        "gripper_camera",
        "rgb8",
        3,
    ),
    (
        Ch::DepthStatic,
        npz::DEPTH_STATIC,
        "static_camera",
        "32FC1",
        4,
    ),
    (
        Ch::DepthGripper,
        npz::DEPTH_GRIPPER,
        "gripper_camera",
        "32FC1",
        4,
    ),
];

/// The two DIGIT sensors, stacked on channels in CALVIN: (channels, key, encoding, item bytes,
/// channels per sensor).
const TACTILE: [([Ch; 2], Key, &str, usize, usize); 2] = [
    (
        [Ch::TactileRgb0, Ch::TactileRgb1],
        npz::RGB_TACTILE,
        "rgb8",
        1,
        3,
    ),
    (
        [Ch::TactileDepth0, Ch::TactileDepth1],
        npz::DEPTH_TACTILE,
        "32FC1",
        4,
        1,
    ),
];

/// The npz members an MCAP conversion reads (what `--skip-bad` checks).
pub fn npz_keys(images: Images, tactile: bool) -> Vec<Key> {
    let mut keys: Vec<Key> = npz::STATE.to_vec();
    if images == Images::Raw {
        keys.extend(CAMERAS.iter().map(|c| c.1));
        if tactile {
            keys.extend(TACTILE.iter().map(|t| t.1));
        }
    }
    keys
}

/// Everything one npz frame contributes, from a single open and one read of the file: the state
/// vectors and the camera (and tactile) members, encoded.
fn npz_frame_messages(
    tree: &Tree,
    dir: &Path,
    frame: u64,
    scene: Scene,
    opts: &Options,
) -> Result<Vec<Msg>> {
    let z = tree.npz(dir, frame)?;
    let keys = npz_keys(Images::Raw, opts.tactile);
    let mut bufs = z.members(&keys)?;
    let f = z.frame_from(frame, &bufs[..4])?;
    let ns = frame_ns(frame);
    let mut planes = Vec::with_capacity(8);
    for (i, (ch, key, frame_id, encoding, bpp)) in CAMERAS.into_iter().enumerate() {
        let (h, w) = (key.shape[0] as u32, key.shape[1] as u32);
        let buf = std::mem::take(&mut bufs[4 + i]);
        let r = z.data_in(key, &buf)?;
        let wire = match ch {
            Ch::DepthStatic | Ch::DepthGripper => Wire::Ros,
            _ => Wire::Raw,
        };
        let (m, start) = image_message(wire, ns, frame_id, h, w, encoding, bpp, buf, r);
        planes.push((ch, m, start));
    }
    if opts.tactile {
        for (i, (chs, key, encoding, item, c)) in TACTILE.into_iter().enumerate() {
            let (h, w) = (key.shape[0] as usize, key.shape[1] as usize);
            let buf = &bufs[8 + i];
            let r = z.data_in(key, buf)?;
            let sensors = split_channels(&buf[r], h, w, item, c);
            for (k, (ch, data)) in chs.into_iter().zip(sensors).enumerate() {
                let (fid, px) = (format!("tactile_{k}"), (item * c) as u32);
                let end = data.len();
                let (m, start) = image_message(
                    Wire::Raw,
                    ns,
                    &fid,
                    h as u32,
                    w as u32,
                    encoding,
                    px,
                    data,
                    PREFIX..end,
                );
                planes.push((ch, m, start));
            }
        }
    }
    Ok(frame_messages(&f, scene, opts, planes))
}

/// The encoded messages of one frame, in write order.
fn frame_messages(f: &Frame, scene: Scene, opts: &Options, images: Vec<Msg>) -> Vec<Msg> {
    let ns = frame_ns(f.frame);
    let names = |v: Vec<schema::Field>| v.into_iter().map(|x| x.name).collect::<Vec<_>>();
    let so = f.so(scene, opts.block_order);
    let mut out = vec![
        (
            Ch::RobotObs,
            cdr::joint_state(ns, &names(schema::ro()), &f.robot_obs),
            0,
        ),
        (
            Ch::SceneObs,
            cdr::joint_state(ns, &names(schema::so(opts.block_order)), &so),
            0,
        ),
        (
            Ch::Actions,
            cdr::joint_state(ns, &names(schema::action()), &f.actions),
            0,
        ),
        (
            Ch::RelActions,
            cdr::joint_state(ns, &names(schema::rel_action()), &f.rel_actions),
            0,
        ),
    ];
    // TF: world -> tcp, and world -> each block by colour (whatever the SO order of the file).
    let colour = f.so(scene, BlockOrder::Colour);
    let mut tfs = vec![transform(ns, "tcp", &f.robot_obs[0..6])];
    for (c, name) in COLOURS.iter().enumerate() {
        tfs.push(transform(
            ns,
            &format!("{name}_block"),
            &colour[6 + 6 * c..12 + 6 * c],
        ));
    }
    tfs.extend(s3d::camera_transforms(ts(ns)));
    out.push((Ch::Tf, pb(&FrameTransforms { transforms: tfs }), 0));
    out.extend(images);
    out
}

/// The scene's messages of a file, sent at its first frame: blocks, TCP marker and path, cameras.
fn scene_messages(ns: u64, scene: Scene, path: &[[f64; 3]]) -> Vec<(Ch, Vec<u8>)> {
    let t = ts(ns);
    vec![
        (Ch::BlockRed, pb(&s3d::block(t, 0, scene))),
        (Ch::BlockBlue, pb(&s3d::block(t, 1, scene))),
        (Ch::BlockPink, pb(&s3d::block(t, 2, scene))),
        (Ch::BlockCubes, pb(&s3d::block_cubes(t, scene))),
        (Ch::TcpMarker, pb(&s3d::tcp_marker(t))),
        (Ch::TcpPath, pb(&s3d::tcp_path(t, path))),
        (
            Ch::StaticCalibration,
            pb(&s3d::calibration(t, s3d::STATIC_CAMERA, s3d::STATIC)),
        ),
        (
            Ch::GripperCalibration,
            pb(&s3d::calibration(t, s3d::GRIPPER_CAMERA, s3d::GRIPPER)),
        ),
    ]
}

/// Annotations per `calvin.annotations` Metadata record: one record for any real CALVIN file
/// (a recording holds ~1,500 at most), several for a pathological side file.
const ANNOTATIONS_PER_RECORD: usize = 1000;

pub fn annotation_json(a: &Annotation) -> serde_json::Value {
    json!({
        "split": a.split, "lang_folder": a.lang_folder, "index": a.index, "task": a.task,
        "task_id": a.task_id, "instruction": a.instruction, "start": a.start, "end": a.end,
        "embedding": a.embedding,
    })
}

fn annotation_cdr(a: &Annotation) -> Vec<u8> {
    let mut w = cdr::Writer::new();
    w.header(frame_ns(a.start), "world");
    w.string(&a.split);
    w.string(&a.lang_folder);
    w.i64(a.index as i64);
    w.string(&a.task);
    w.i32(a.task_id.map_or(-1, |t| t as i32));
    w.string(&a.instruction);
    w.i64(a.start as i64);
    w.i64(a.end as i64);
    w.f32s(a.embedding.as_deref().unwrap_or(&[]));
    w.finish()
}

/// What one file covers.
/// The files a recording is written to: `(first, last)` frames of each, at most `max` frames
/// a file (one file when `max` is none).
pub fn slice_ranges(ep: &Episode, max: Option<u64>) -> Vec<(u64, u64)> {
    let step = max.unwrap_or(ep.len()).max(1);
    let mut out = Vec::new();
    let mut first = ep.start;
    while first <= ep.end {
        let last = first.saturating_add(step - 1).min(ep.end);
        out.push((first, last));
        first = last + 1;
    }
    out
}

pub struct Slice<'a> {
    pub split: &'a Split,
    pub episode: &'a Episode,
    pub first: u64,
    pub last: u64,
    pub annotations: Vec<&'a Annotation>,
    pub task_embeddings: Option<&'a (usize, Vec<TaskEmbedding>)>,
    pub statistics_yaml: Option<Vec<u8>>,
}

/// Frames read and encoded ahead of the writer (images make a frame ~600 KB of messages): bounds
/// memory to ~40 MB a file whatever its length, and keeps the pool fed while zstd runs.
const IN_FLIGHT: usize = 64;
const CHUNK_BYTES: u64 = 8 << 20;

/// A counting semaphore: the feeder takes a slot per frame it starts, the writer gives one back
/// per frame it has written. `stop` wakes and ends the feeder.
struct Slots {
    state: std::sync::Mutex<(usize, bool)>,
    cv: std::sync::Condvar,
}

impl Slots {
    fn new(n: usize) -> Slots {
        Slots {
            state: std::sync::Mutex::new((n, false)),
            cv: std::sync::Condvar::new(),
        }
    }
    fn acquire(&self) -> bool {
        let mut g = self.state.lock().expect("slots");
        while g.0 == 0 && !g.1 {
            g = self.cv.wait(g).expect("slots");
        }
        if g.1 {
            return false;
        }
        g.0 -= 1;
        true
    }
    fn release(&self) {
        self.state.lock().expect("slots").0 += 1;
        self.cv.notify_one();
    }
    fn stop(&self) {
        self.state.lock().expect("slots").1 = true;
        self.cv.notify_all();
    }
}

/// Write one file; `progress` hears how many frames were written, as they are.
pub fn write_slice(
    path: &Path,
    s: &Slice,
    opts: &Options,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Written> {
    let tmp = temp_name(path);
    let r = write_to(&tmp, s, opts, progress);
    if let Err(e) = r {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path).at(path)?;
    let bytes = std::fs::metadata(path).at(path)?.len();
    Ok(Written {
        path: path.display().to_string(),
        rows: s.last - s.first + 1,
        bytes,
    })
}

fn write_to(tmp: &Path, s: &Slice, opts: &Options, progress: &(dyn Fn(u64) + Sync)) -> Result<()> {
    let mcap_err =
        |e: mcap::McapError| Error::new(tmp, format!("MCAP: {}", crate::error::chain(&e)));
    let file = crate::fsx::create_new(tmp)?;
    let (compression, level) = match opts.compression {
        Compression::Zstd => (Some(mcap::Compression::Zstd), opts.zstd_level),
        Compression::Lz4 => (Some(mcap::Compression::Lz4), 0),
        Compression::None => (None, 0),
    };
    let mut w = mcap::WriteOptions::new()
        .compression(compression)
        .compression_level(level)
        // zstd in this thread: the rayon pool is already busy inflating and encoding the next
        // batch, so zstd worker threads would only add contention.
        .compression_threads(0)
        // 8 MiB chunks (~13 frames with images): zstd finds more across frames than in 1 MiB
        // (296 vs 387 MB for 2,000 bench frames) and runs 8% faster; viewers still seek finely.
        .chunk_size(Some(CHUNK_BYTES))
        .profile("")
        .library(format!("calvin-tool {}", env!("CARGO_PKG_VERSION")))
        .create(BufWriter::with_capacity(1 << 20, file))
        .map_err(mcap_err)?;
    let ep = s.episode;

    // Metadata and attachments first: a reader learns the layout without inflating a chunk.
    let recording = BTreeMap::from([
        ("split".to_string(), s.split.name.clone()),
        ("scene".into(), ep.scene.letter().into()),
        ("episode".into(), ep.index.to_string()),
        ("episode_first_frame".into(), ep.start.to_string()),
        ("episode_last_frame".into(), ep.end.to_string()),
        ("first_frame".into(), s.first.to_string()),
        ("last_frame".into(), s.last.to_string()),
        (
            "block_order".into(),
            format!("{:?}", opts.block_order).to_lowercase(),
        ),
        ("lang_folder".into(), opts.lang_folder.clone()),
        ("source".into(), opts.source.clone()),
        (
            "calvin_tool_version".into(),
            env!("CARGO_PKG_VERSION").into(),
        ),
        (
            "timestamp".into(),
            "log_time = publish_time = frame * 1e9 / 30 ns (nominal 30 Hz; CALVIN stores no clock)"
                .into(),
        ),
        (
            "conventions".into(),
            crate::model::conventions().to_string(),
        ),
    ]);
    w.write_metadata(&mcap::records::Metadata {
        name: topics::META_RECORDING.into(),
        metadata: recording,
    })
    .map_err(mcap_err)?;
    // In records of at most ANNOTATIONS_PER_RECORD (readers merge records of one name): the
    // `mcap` crate copies a record's map twice while writing it, so one record of 40,000
    // annotations with their embeddings took ~1 GB; a batch bounds that copy.
    for batch in s.annotations.chunks(ANNOTATIONS_PER_RECORD) {
        let anns: BTreeMap<String, String> = batch
            .iter()
            .map(|a| (format!("{:08}", a.index), annotation_json(a).to_string()))
            .collect();
        w.write_metadata(&mcap::records::Metadata {
            name: topics::META_ANNOTATIONS.into(),
            metadata: anns,
        })
        .map_err(mcap_err)?;
    }
    if s.annotations.is_empty() {
        w.write_metadata(&mcap::records::Metadata {
            name: topics::META_ANNOTATIONS.into(),
            metadata: BTreeMap::new(),
        })
        .map_err(mcap_err)?;
    }
    // Attachments stamped at the file's first frame.
    let attach =
        |w: &mut mcap::Writer<BufWriter<File>>, name: &str, media_type: &str, data: &[u8]| {
            let t = frame_ns(s.first);
            let a = mcap::Attachment {
                log_time: t,
                create_time: t,
                name: name.into(),
                media_type: media_type.into(),
                data: data.into(),
            };
            w.attach(&a).map_err(mcap_err)
        };
    if let Some(yaml) = &s.statistics_yaml {
        attach(&mut w, topics::ATT_STATISTICS, "application/yaml", yaml)?;
    }
    if let Some((dim, rows)) = s.task_embeddings {
        let doc = json!({"lang_folder": opts.lang_folder, "embedding_dim": dim, "rows": rows.iter().map(|r| json!({
            "task": r.task, "index": r.index, "instruction": r.instruction, "embedding": r.embedding})).collect::<Vec<_>>()});
        attach(
            &mut w,
            topics::ATT_TASK_EMBEDDINGS,
            "application/json",
            doc.to_string().as_bytes(),
        )?;
    }

    let ch = register(&mut w, opts).map_err(mcap_err)?;
    let dir = match &s.split.store {
        FrameStore::Npz(d) => Some(d.clone()),
        FrameStore::Mcap(_) | FrameStore::Parquet(_) => None,
    };
    if opts.images == Images::Raw && dir.is_none() {
        return Err(Error::msg(
            "images can only be converted from CALVIN npz (use --images none for an MCAP or Parquet source)",
        ));
    }
    let send =
        |w: &mut mcap::Writer<BufWriter<File>>, c: Ch, frame: u64, data: &[u8]| -> Result<()> {
            let ns = frame_ns(frame);
            let header = mcap::records::MessageHeader {
                channel_id: ch.ids[c as usize],
                sequence: frame as u32,
                log_time: ns,
                publish_time: ns,
            };
            w.write_to_known_channel(&header, data).map_err(mcap_err)
        };

    // Frames are read, inflated and encoded as independent rayon tasks, at most IN_FLIGHT at a
    // time, while this thread writes (and zstd-compresses) them in frame order as they complete.
    // No batch barrier: a pool thread never waits for a slow frame of its batch.
    let npz_dir = dir.filter(|_| opts.images == Images::Raw);
    let mut frames: Vec<Frame> = Vec::new();
    if npz_dir.is_none() {
        s.split.for_each_chunk(ep, |c| {
            frames.extend(
                c.iter()
                    .filter(|f| s.first <= f.frame && f.frame <= s.last)
                    .cloned(),
            );
            Ok(())
        })?;
    }
    let ids: Vec<u64> = match &npz_dir {
        Some(_) => (s.first..=s.last).collect(),
        None => frames.iter().map(|f| f.frame).collect(),
    };
    // The file's TCP path goes out with its first frame: from the frames at hand, or (images
    // from npz) a state-only pass first, ~1% of inflating the images.
    let mut path: Vec<[f64; 3]> = Vec::with_capacity(ids.len());
    if npz_dir.is_some() {
        s.split
            .for_each_chunk_in(ep, s.first, s.last, crate::source::CHUNK, |c| {
                path.extend(
                    c.iter()
                        .map(|f| [f.robot_obs[0], f.robot_obs[1], f.robot_obs[2]]),
                );
                Ok(())
            })?;
    } else {
        path.extend(
            frames
                .iter()
                .map(|f| [f.robot_obs[0], f.robot_obs[1], f.robot_obs[2]]),
        );
    }
    let mut anns: Vec<&&Annotation> = s.annotations.iter().collect();
    anns.sort_by_key(|a| (a.start, a.index));
    let mut next_ann = 0;
    let slots = Slots::new(IN_FLIGHT);
    let encode = |i: usize| -> Result<Vec<Msg>> {
        Ok(match &npz_dir {
            Some(d) => crate::error::catch(&npz::frame_file(d, ids[i]), || {
                npz_frame_messages(&s.split.tree, d, ids[i], ep.scene, opts)
            })?,
            None => frame_messages(&frames[i], ep.scene, opts, Vec::new()),
        })
    };
    let written = std::thread::scope(|scope| -> Result<usize> {
        // However this closure ends (an error from any frame, a write error), the feeder must
        // stop waiting for slots that will never be released, or the scope never joins.
        struct StopOnDrop<'s>(&'s Slots);
        impl Drop for StopOnDrop<'_> {
            fn drop(&mut self) {
                self.0.stop();
            }
        }
        let _stop = StopOnDrop(&slots);
        let (tx, rx) = std::sync::mpsc::channel::<(usize, Result<Vec<Msg>>)>();
        let (slots, encode, n) = (&slots, &encode, ids.len());
        scope.spawn(move || {
            // Spawns from this (non-pool) thread; the pool runs them.
            rayon::in_place_scope(|pool| {
                for i in 0..n {
                    if !slots.acquire() {
                        break;
                    }
                    let tx = tx.clone();
                    pool.spawn(move |_| {
                        let _ = tx.send((i, encode(i)));
                    });
                }
            });
        });
        let mut ready: BTreeMap<usize, Result<Vec<Msg>>> = BTreeMap::new();
        let mut next = 0;
        let mut unreported = 0u64;
        for (i, r) in rx {
            ready.insert(i, r);
            while let Some(r) = ready.remove(&next) {
                let msgs = r?;
                let frame = ids[next];
                let ns = frame_ns(frame);
                if next == 0 {
                    for (c, data) in scene_messages(ns, ep.scene, &path) {
                        send(&mut w, c, frame, &data)?;
                    }
                }
                for (c, data, start) in msgs {
                    send(&mut w, c, frame, &data[start..])?;
                }
                while next_ann < anns.len() && anns[next_ann].start <= frame {
                    let a = anns[next_ann];
                    let log = Log {
                        timestamp: ts(ns),
                        level: 2, // INFO
                        message: format!("{} [{}, {}): {}", a.task, a.start, a.end, a.instruction),
                        name: a.task.clone(),
                        file: a.lang_folder.clone(),
                        line: a.index as u32,
                    };
                    send(&mut w, Ch::Language, frame, &pb(&log))?;
                    send(&mut w, Ch::Annotation, frame, &annotation_cdr(a))?;
                    next_ann += 1;
                }
                slots.release();
                next += 1;
                unreported += 1;
                if unreported == 64 || next == ids.len() {
                    progress(unreported);
                    unreported = 0;
                }
            }
        }
        Ok(next)
    })?;
    // Every frame must have come back: a task that vanished (a panic) is never a short file.
    if written != ids.len() {
        return Err(Error::new(
            tmp,
            format!("wrote {written} of {} frames", ids.len()),
        ));
    }
    w.finish().map_err(mcap_err)?;
    let buf = w.into_inner();
    buf.into_inner()
        .map_err(|e| Error::new(tmp, e.to_string()))?;
    Ok(())
}

/// `--to mcap`: one file per recording of each split, sliced at `max` frames, in
/// OUT/mcap/<split>/episode_<first>_<last>.mcap.
pub struct McapSink {
    /// Its `source` is the feed's.
    pub opts: Options,
    /// `--mcap-max-frames` (None: one file per recording).
    pub max: Option<u64>,
}

impl super::Sink for McapSink {
    fn target(&self) -> &'static str {
        "mcap"
    }

    fn keys(&self) -> Vec<Key> {
        npz_keys(self.opts.images, self.opts.tactile)
    }

    fn cuts(&self, splits: &[&Split]) -> Option<Vec<u64>> {
        let mut at = Vec::new();
        let mut base = 0;
        for ep in splits.iter().flat_map(|s| s.episodes.iter()) {
            for (f, _) in slice_ranges(ep, self.max) {
                at.push(base + f - ep.start);
            }
            base += ep.len();
        }
        Some(at)
    }

    /// Shards can be cut only where an MCAP file starts: say so when that leaves some shards
    /// with far fewer frames than others (an empty shard wastes a Slurm task), and what
    /// balances them.
    fn planned(&self, shard_frames: Option<&[u64]>) -> Result<()> {
        let Some(sizes) = shard_frames else {
            return Ok(());
        };
        let n = sizes.len();
        let mean = sizes.iter().sum::<u64>() as f64 / n as f64;
        let small: Vec<usize> = (0..n).filter(|&i| (sizes[i] as f64) < mean / 2.0).collect();
        if small.is_empty() {
            return Ok(());
        }
        let empty = small.iter().filter(|&&i| sizes[i] == 0).count();
        let limit = self
            .max
            .map_or(String::new(), |m| format!(" and every {m} frames"));
        let fix = ((mean / 2.0) as u64).max(1);
        // every shard's size for a readable count of shards; a Slurm array of 1,000 gets the count
        let sizes = if n <= 32 {
            format!("; frames per shard: {sizes:?}")
        } else {
            String::new()
        };
        crate::note!(
            "warning: {} of {n} shards get less than half their share of {:.0} frames ({empty} \
             none{sizes}): MCAP files start only at recordings{limit}; --mcap-max-frames {fix} \
             (or fewer shards) balances them",
            small.len(),
            mean,
        );
        Ok(())
    }

    fn split(
        &mut self,
        feed: &dyn super::Feed,
        out: &super::output::Output,
    ) -> Result<Vec<Written>> {
        let s = feed.split();
        let dir = out.dir().join("mcap").join(&s.name);
        crate::fsx::create_dir_all(&dir)?;
        let lang = s.lang_folder(&self.opts.lang_folder);
        let stats = match &s.store {
            FrameStore::Npz(d) if s.has_statistics => {
                Some(s.tree.read(&d.join("statistics.yaml"), 64 << 20)?)
            }
            _ => None,
        };
        let mut slices = Vec::new();
        for p in feed.pieces() {
            let ep = &s.episodes[p.episode];
            // A shard's pieces start and end at file boundaries (the plan cuts only there).
            for (first, last) in slice_ranges(ep, self.max)
                .into_iter()
                .filter(|&(f, _)| p.first <= f && f <= p.last)
            {
                slices.push(Slice {
                    split: s,
                    episode: ep,
                    first,
                    last,
                    annotations: lang.map_or(vec![], |l| {
                        l.annotations
                            .iter()
                            .filter(|x| first <= x.start && x.start <= last)
                            .collect()
                    }),
                    task_embeddings: lang.and_then(|l| l.task_embeddings.as_ref()),
                    statistics_yaml: stats.clone(),
                });
            }
        }
        // Files are written one per core at a time: each file's zstd runs serially in its
        // writer thread, and with one writer the inflating cores wait on it
        // (docs/BENCHMARKS.md). Every writer shares the rayon pool for reading and encoding.
        let n_frames: u64 = slices.iter().map(|sl| sl.last - sl.first + 1).sum();
        let pb = feed.bar(n_frames, "mcap");
        let opts = &Options {
            source: feed.source().to_string(),
            ..self.opts.clone()
        };
        let written = feed.parallel(slices.len(), &|i| {
            let sl = &slices[i];
            let path = dir.join(format!("episode_{:07}_{:07}.mcap", sl.first, sl.last));
            let r = crate::error::catch(&path, || write_slice(&path, sl, opts, &|n| pb.inc(n)));
            if r.is_ok() {
                out.sync_soon(&path);
            }
            r
        });
        pb.finish_and_clear();
        written
    }
}
