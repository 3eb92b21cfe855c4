//! Reading a split's frames (and images) for the writer, in episodes and chunks, in parallel.

use std::path::Path;

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::model::Frame;
use crate::source::calvin::npz::{self, Key};
use crate::source::{FrameStore, Split};
use episodes::Plan;

use super::*;

/// A chunk of one episode's state frames as read.
pub(super) struct Chunk {
    pub(super) episode: usize,
    pub(super) frames: Vec<Frame>,
}

/// Frames read per parallel batch (the camera frames of 128 frames are ~17 MB).
pub(super) const READ_CHUNK: u64 = 128;

/// Read the state frames of episodes `range` in order on a thread of its own (inflating in
/// parallel on the rayon pool), handing chunks to `f` on this thread.
pub(super) fn read_episodes(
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
pub(super) struct FrameCache {
    pub(super) recording: Option<usize>,
    pub(super) frames: std::collections::BTreeMap<u64, Frame>,
}

impl FrameCache {
    /// The episode's frames, reading only those not read before in this recording.
    pub(super) fn frames(&mut self, s: &Split, ep: &episodes::Episode) -> Result<Vec<Frame>> {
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
