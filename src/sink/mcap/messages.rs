//! A frame's messages, encoded: the state vectors, the cameras (images encoded in place around
//! their pixels), the tactile sensors, the scene drawn at a file's first frame, the annotations.

use std::mem::MaybeUninit;
use std::path::Path;

use foxglove::messages::{
    FrameTransform, FrameTransforms, Quaternion, RawImage, Timestamp, Vector3,
};
use foxglove::Encode;
use serde_json::json;

use super::channels::Ch;
use super::{frame_ns, Images, Options};
use crate::derive::pose::quat_from_euler;
use crate::error::Result;
use crate::model::{Annotation, BlockOrder, Frame, Scene, COLOURS};
use crate::msg::{cdr, scene as s3d};
use crate::schema;
use crate::source::calvin::npz::{self, Key};
use crate::source::calvin::Tree;

pub(super) fn ts(ns: u64) -> Option<Timestamp> {
    Some(Timestamp::new(
        (ns / 1_000_000_000) as u32,
        (ns % 1_000_000_000) as u32,
    ))
}

pub(super) fn pb<T: Encode>(m: &T) -> Vec<u8> {
    let mut v = Vec::with_capacity(m.encoded_len().unwrap_or(64));
    m.encode(&mut v).expect("a Vec grows");
    v
}

pub(super) fn transform(ns: u64, child: &str, p: &[f64]) -> FrameTransform {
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

/// An encoded message: bytes `buf[start..]` (images are encoded in place, see [`image_message`]).
pub(super) type Msg = (Ch, Vec<u8>, usize);

/// How an image message is encoded: foxglove `RawImage` (protobuf), or ROS 2
/// `sensor_msgs/msg/Image` (CDR; the depth cameras, which Rerun then draws as depth).
#[derive(Clone, Copy, PartialEq)]
pub(super) enum Wire {
    Raw,
    Ros,
}

/// An image message built around its pixels without copying them: `buf[data]` holds the pixels
/// (after an npy header, or a reserved prefix); every other field is encoded just before them
/// (for protobuf by the foxglove schema's encoder, then the `data` field's tag and length, since
/// protobuf fields may come in any order; for CDR everything up to the `data` length). Returns the
/// buffer and where the message starts in it.
#[allow(clippy::too_many_arguments)]
pub(super) fn image_message(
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
pub(super) const PREFIX: usize = 96;

/// Split a (H, W, 2C) tactile array into its two sensors' (H, W, C) planes, each after PREFIX
/// bytes of room for [`image_message`].
pub(super) fn split_channels(
    data: &[u8],
    h: usize,
    w: usize,
    item: usize,
    c: usize,
) -> [Vec<u8>; 2] {
    // A pixel's bytes as a fixed-size copy for CALVIN's two sensors (rgb8: 3, 32FC1: 4): a
    // slice copy of a length known only at run time is a memcpy call per pixel (76,800 a
    // frame, 6-7% of a full convert's CPU in perf).
    match c * item {
        3 => split_fixed::<3>(data, h * w),
        4 => split_fixed::<4>(data, h * w),
        px => split_any(data, h * w, px),
    }
}

fn split_fixed<const N: usize>(data: &[u8], pixels: usize) -> [Vec<u8>; 2] {
    split_with(data, pixels, N, |p, x, y| {
        // N is a constant here: the copies compile to moves.
        put(x, &p[..N]);
        put(y, &p[N..]);
    })
}

fn split_any(data: &[u8], pixels: usize, px: usize) -> [Vec<u8>; 2] {
    split_with(data, pixels, px, |p, x, y| {
        put(x, &p[..px]);
        put(y, &p[px..]);
    })
}

/// `src` into `dst`, of its length (`<[MaybeUninit<u8>]>::write_copy_of_slice`, Rust 1.93).
#[inline(always)]
fn put(dst: &mut [MaybeUninit<u8>], src: &[u8]) {
    assert_eq!(dst.len(), src.len());
    // SAFETY: both are `src.len()` bytes (asserted), in different buffers, and MaybeUninit<u8>
    // has u8's layout.
    unsafe {
        std::ptr::copy_nonoverlapping(src.as_ptr(), dst.as_mut_ptr().cast::<u8>(), src.len())
    };
}

/// The two planes of `pixels` pixels of `px` bytes, each after PREFIX bytes, written straight
/// into their capacity: zeroing two 115 KB planes first was 1.2 % of a full convert's CPU
/// (memset, in perf), and appending a pixel at a time cost more than that.
fn split_with(
    data: &[u8],
    pixels: usize,
    px: usize,
    copy: impl Fn(&[u8], &mut [MaybeUninit<u8>], &mut [MaybeUninit<u8>]),
) -> [Vec<u8>; 2] {
    let n = pixels * px;
    let data = &data[..2 * n];
    let mut planes = [
        Vec::with_capacity(PREFIX + n),
        Vec::with_capacity(PREFIX + n),
    ];
    for v in &mut planes {
        v.resize(PREFIX, 0);
    }
    let [a, b] = &mut planes;
    let (x, y) = (
        &mut a.spare_capacity_mut()[..n],
        &mut b.spare_capacity_mut()[..n],
    );
    for ((p, x), y) in data
        .chunks_exact(2 * px)
        .zip(x.chunks_exact_mut(px))
        .zip(y.chunks_exact_mut(px))
    {
        copy(p, x, y);
    }
    for v in &mut planes {
        // SAFETY: the loop above wrote all `n` bytes after PREFIX: `data` is exactly `pixels`
        // chunks of 2 * px bytes, and each wrote a chunk of px into both planes' first `n`.
        unsafe { v.set_len(PREFIX + n) };
    }
    planes
}

/// Cameras as RawImage: (channel, npz key, frame id, encoding, bytes per pixel).
pub(super) const CAMERAS: [(Ch, Key, &str, &str, u32); 4] = [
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
pub(super) const TACTILE: [([Ch; 2], Key, &str, usize, usize); 2] = [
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

/// Everything one npz frame contributes, from a single open and one read of the file (and its
/// TCP position, which the writer checks against the file's path drawn before it): the state
/// vectors and the camera (and tactile) members, encoded.
pub(super) fn npz_frame_messages(
    tree: &Tree,
    dir: &Path,
    frame: u64,
    scene: Scene,
    opts: &Options,
) -> Result<(Vec<Msg>, [f64; 3])> {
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
    let tcp = [f.robot_obs[0], f.robot_obs[1], f.robot_obs[2]];
    Ok((frame_messages(&f, scene, opts, planes), tcp))
}

/// The encoded messages of one frame, in write order.
pub(super) fn frame_messages(
    f: &Frame,
    scene: Scene,
    opts: &Options,
    images: Vec<Msg>,
) -> Vec<Msg> {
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
pub(super) fn scene_messages(ns: u64, scene: Scene, path: &[[f64; 3]]) -> Vec<(Ch, Vec<u8>)> {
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
pub(super) const ANNOTATIONS_PER_RECORD: usize = 1000;

pub fn annotation_json(a: &Annotation) -> serde_json::Value {
    json!({
        "split": a.split, "lang_folder": a.lang_folder, "index": a.index, "task": a.task,
        "task_id": a.task_id, "instruction": a.instruction, "start": a.start, "end": a.end,
        "embedding": a.embedding,
    })
}

pub(super) fn annotation_cdr(a: &Annotation) -> Vec<u8> {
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
