//! Video segments encoded several at once (ffmpeg), each a run of an episode's frames.

use std::path::PathBuf;

use rayon::prelude::*;

use crate::error::Result;
use crate::model::Frame;
use crate::source::{FrameStore, Split};
use episodes::Plan;

use super::*;

/// One episode of an encoded segment: its state frames and per-camera pixel histograms.
pub(super) struct EpisodeFrames {
    pub(super) frames: Vec<Frame>,
    pub(super) hist: Vec<stats::Image>,
}

/// One segment, encoded: its episodes (plan indices from `first`) and its files per camera.
pub(super) struct Segment {
    pub(super) index: usize,
    pub(super) first: usize,
    pub(super) episodes: Vec<EpisodeFrames>,
    pub(super) files: Vec<segments::Encoded>,
}

/// Encode segments `range` of `units`, up to `o.jobs` at once (each: read its frames, both
/// cameras into their own ffmpeg), handing each finished segment to `f` in order.
pub(super) fn encode_segments(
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
