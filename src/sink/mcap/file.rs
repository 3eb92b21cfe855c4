//! One MCAP file: its header records (metadata and attachments first), then its frames, read
//! and encoded in parallel and written in frame order.

use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::Path;

use foxglove::messages::Log;
use serde_json::json;

use super::channels::{register, Ch};
use super::messages::*;
use super::{frame_ns, Compression, Images, Options};
use crate::error::{Error, IoContext, Result};
use crate::model::{Annotation, Episode, Frame};
use crate::msg::topics;
use crate::sink::output::WriteBehind;
use crate::sink::{temp_name, Written};
use crate::source::calvin::npz::{self};
use crate::source::{FrameStore, Split, TaskEmbedding};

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
/// memory to ~10 MB a file whatever its length, and keeps the pool fed while zstd runs. 16, not
/// the 64 before: as fast (both cores stay busy at 2 writers x 16), and peak RSS no longer
/// depends on how far the reading gets ahead (20,000 warm bench frames `--tactile`: 59-65 MiB,
/// was 69-130 MiB; docs/BENCHMARKS.md).
const IN_FLIGHT: usize = 16;
const CHUNK_BYTES: u64 = 8 << 20;
const _: () = assert!(CHUNK_BYTES.is_power_of_two());

/// What zstd is told beyond its level (docs/mcap.md, "Compression"; measured in docs/BENCHMARKS.md).
/// The default (`level` 0) is zstd's level 1 (its fast strategy) with two changes. A window as
/// large as the chunk: a reader inflates a chunk whole, so the window costs it nothing, and a
/// frame's images then match the previous frame's (~600 KB back with `--tactile`; level 1's own
/// window is 512 KiB); it also keeps zstd's streaming input in one piece for the whole chunk (the
/// slower `extDict` match finder ran 17 % of the convert at level 3). And a hash table of 2^17
/// entries instead of 2^13. Against level 3, the default before: 16 % fewer instructions for the
/// whole `--tactile` convert and 3 % smaller files (bench frames; the simulator sample: 2.6 %).
/// An explicit level is zstd's own, unchanged: level 9 with the chunk as window took twice as long.
/// Returns the level to give the `mcap` writer and the parameters set after it.
fn zstd_setting(level: u32) -> (u32, Vec<zstd::zstd_safe::CParameter>) {
    use zstd::zstd_safe::CParameter;
    match level {
        0 => (
            1,
            vec![
                CParameter::WindowLog(CHUNK_BYTES.trailing_zeros()),
                CParameter::HashLog(17),
            ],
        ),
        n => (n, Vec::new()),
    }
}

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

type Writer = mcap::Writer<BufWriter<WriteBehind>>;
/// Writes one message of a channel at a frame's time.
type Send<'a> = dyn Fn(&mut Writer, Ch, u64, &[u8]) -> Result<()> + 'a;

fn write_to(tmp: &Path, s: &Slice, opts: &Options, progress: &(dyn Fn(u64) + Sync)) -> Result<()> {
    match write_with(tmp, s, opts, progress, false) {
        // A frame's state was not what its hint said (an npz whose state members appear twice:
        // numpy reads the last copy): the file again, its path read exactly. Never on CALVIN's
        // own files; the frames written so far are counted again.
        Err(e) if e.detail == PATH_HINT_WRONG => {
            std::fs::remove_file(tmp).at(tmp)?;
            write_with(tmp, s, opts, progress, true)
        }
        r => r,
    }
}

/// The error a frame's encoding returns when its TCP position differs from the path's hint.
const PATH_HINT_WRONG: &str = "the TCP path's hint differs from the frame";

fn write_with(
    tmp: &Path,
    s: &Slice,
    opts: &Options,
    progress: &(dyn Fn(u64) + Sync),
    exact_path: bool,
) -> Result<()> {
    let mcap_err = |e: mcap::McapError| mcap_error(tmp, e);
    let mut w = open(tmp, opts)?;
    header_records(&mut w, s, opts).map_err(mcap_err)?;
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
    let send = |w: &mut Writer, c: Ch, frame: u64, data: &[u8]| -> Result<()> {
        let ns = frame_ns(frame);
        let header = mcap::records::MessageHeader {
            channel_id: ch.ids[c as usize],
            sequence: frame as u32,
            log_time: ns,
            publish_time: ns,
        };
        w.write_to_known_channel(&header, data).map_err(mcap_err)
    };
    let npz_dir = dir.filter(|_| opts.images == Images::Raw);
    let work = Work::gather(s, npz_dir, exact_path)?;
    let written = write_frames(&mut w, s, opts, &work, &send, progress)?;
    // Every frame must have come back: a task that vanished (a panic) is never a short file.
    if written != work.ids.len() {
        return Err(Error::new(
            tmp,
            format!("wrote {written} of {} frames", work.ids.len()),
        ));
    }
    w.finish().map_err(mcap_err)?;
    let buf = w.into_inner();
    buf.into_inner()
        .map_err(|e| Error::new(tmp, e.to_string()))?
        .finish()
        .at(tmp)?;
    Ok(())
}

fn mcap_error(tmp: &Path, e: mcap::McapError) -> Error {
    Error::new(tmp, format!("MCAP: {}", crate::error::chain(&e)))
}

/// The writer, with the chunking and compression every file uses.
fn open(tmp: &Path, opts: &Options) -> Result<Writer> {
    let file = crate::fsx::create_new(tmp)?;
    let (compression, (level, zstd_parameters)) = match opts.compression {
        Compression::Zstd => (Some(mcap::Compression::Zstd), zstd_setting(opts.zstd_level)),
        Compression::Lz4 => (Some(mcap::Compression::Lz4), (0, Vec::new())),
        Compression::None => (None, (0, Vec::new())),
    };
    mcap::WriteOptions::new()
        .compression(compression)
        .compression_level(level)
        .zstd_parameters(zstd_parameters)
        // zstd in this thread: the rayon pool is already busy inflating and encoding the next
        // batch, so zstd worker threads would only add contention.
        .compression_threads(0)
        // 8 MiB chunks (~13 frames with images): zstd finds more across frames than in 1 MiB
        // (296 vs 387 MB for 2,000 bench frames) and runs 8% faster; viewers still seek finely.
        .chunk_size(Some(CHUNK_BYTES))
        .profile("")
        .library(format!("calvin-tool {}", env!("CARGO_PKG_VERSION")))
        // The file is flushed while the cores compress (`WriteBehind`).
        .create(BufWriter::with_capacity(1 << 20, WriteBehind::new(file)))
        .map_err(|e| mcap_error(tmp, e))
}

/// Metadata and attachments, first: a reader learns the layout without inflating a chunk.
fn header_records(w: &mut Writer, s: &Slice, opts: &Options) -> mcap::McapResult<()> {
    let ep = s.episode;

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
    })?;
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
        })?;
    }
    if s.annotations.is_empty() {
        w.write_metadata(&mcap::records::Metadata {
            name: topics::META_ANNOTATIONS.into(),
            metadata: BTreeMap::new(),
        })?;
    }
    // Attachments stamped at the file's first frame.
    let attach = |w: &mut Writer, name: &str, media_type: &str, data: &[u8]| {
        let t = frame_ns(s.first);
        let a = mcap::Attachment {
            log_time: t,
            create_time: t,
            name: name.into(),
            media_type: media_type.into(),
            data: data.into(),
        };
        w.attach(&a)
    };
    if let Some(yaml) = &s.statistics_yaml {
        attach(w, topics::ATT_STATISTICS, "application/yaml", yaml)?;
    }
    if let Some((dim, rows)) = s.task_embeddings {
        let doc = json!({"lang_folder": opts.lang_folder, "embedding_dim": dim, "rows": rows.iter().map(|r| json!({
            "task": r.task, "index": r.index, "instruction": r.instruction, "embedding": r.embedding})).collect::<Vec<_>>()});
        attach(
            w,
            topics::ATT_TASK_EMBEDDINGS,
            "application/json",
            doc.to_string().as_bytes(),
        )?;
    }

    Ok(())
}

/// The frames a file holds, gathered before any is written.
struct Work {
    /// Images from npz: frames are read (and inflated) by the encoding tasks.
    npz_dir: Option<std::path::PathBuf>,
    /// Otherwise the frames themselves, read here.
    frames: Vec<Frame>,
    ids: Vec<u64>,
    /// The file's TCP path (drawn with its first frame).
    path: Vec<[f64; 3]>,
}

impl Work {
    fn gather(s: &Slice, npz_dir: Option<std::path::PathBuf>, exact_path: bool) -> Result<Work> {
        let ep = s.episode;
        // Frames are read, inflated and encoded as independent rayon tasks, at most IN_FLIGHT at a
        // time, while this thread writes (and zstd-compresses) them in frame order as they complete.
        // No batch barrier: a pool thread never waits for a slow frame of its batch.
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
        // from npz) a state-only pass first, ~1% of inflating the images. From a release zip it
        // reads hints (each member's first bytes, not the member inflated whole a second time),
        // which `write_frames` checks against every frame.
        let mut path: Vec<[f64; 3]> = Vec::with_capacity(ids.len());
        if npz_dir.is_some() {
            let tcp = |c: &[Frame]| {
                path.extend(
                    c.iter()
                        .map(|f| [f.robot_obs[0], f.robot_obs[1], f.robot_obs[2]]),
                );
                Ok(())
            };
            let (a, z, n) = (s.first, s.last, crate::source::CHUNK);
            use crate::source::calvin::Tree;
            let read: fn(&Tree, &std::path::Path, u64) -> Result<Frame> = if exact_path {
                Tree::read_frame
            } else {
                Tree::state_hint
            };
            s.split.for_each_chunk_read_by(ep, a, z, n, read, tcp)?;
        } else {
            path.extend(
                frames
                    .iter()
                    .map(|f| [f.robot_obs[0], f.robot_obs[1], f.robot_obs[2]]),
            );
        }
        Ok(Work {
            npz_dir,
            frames,
            ids,
            path,
        })
    }
}

/// Frames are read, inflated and encoded as independent rayon tasks, at most IN_FLIGHT at a
/// time, while this thread writes (and zstd-compresses) them in frame order as they complete,
/// each frame's annotations after it. Returns how many frames were written.
fn write_frames(
    w: &mut Writer,
    s: &Slice,
    opts: &Options,
    work: &Work,
    send: &Send,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<usize> {
    let ep = s.episode;
    let Work {
        npz_dir,
        frames,
        ids,
        path,
    } = work;
    let mut anns: Vec<&&Annotation> = s.annotations.iter().collect();
    anns.sort_by_key(|a| (a.start, a.index));
    let mut next_ann = 0;
    let slots = Slots::new(IN_FLIGHT);
    let encode = |i: usize| -> Result<Vec<Msg>> {
        Ok(match &npz_dir {
            Some(d) => {
                let (msgs, tcp) = crate::error::catch(&npz::frame_file(d, ids[i]), || {
                    npz_frame_messages(&s.split.tree, d, ids[i], ep.scene, opts)
                })?;
                // Bit for bit (a NaN equals itself): the path drawn is the frames' own.
                if path.get(i).map(|p| p.map(f64::to_bits)) != Some(tcp.map(f64::to_bits)) {
                    return Err(Error::msg(PATH_HINT_WRONG));
                }
                msgs
            }
            None => frame_messages(&frames[i], ep.scene, opts, Vec::new()),
        })
    };
    std::thread::scope(|scope| -> Result<usize> {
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
                    for (c, data) in scene_messages(ns, ep.scene, path) {
                        send(w, c, frame, &data)?;
                    }
                }
                for (c, data, start) in msgs {
                    send(w, c, frame, &data[start..])?;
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
                    send(w, Ch::Language, frame, &pb(&log))?;
                    send(w, Ch::Annotation, frame, &annotation_cdr(a))?;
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
    })
}
