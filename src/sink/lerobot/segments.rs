//! Video segments: the unit of encoding, of sharding and of a video file.
//!
//! A split's LeRobot episodes are grouped, in order, into segments of consecutive episodes
//! holding at least `--lerobot-segment-frames` frames (the last one may hold fewer; an episode
//! longer than that is a segment of its own). Each segment is encoded by its own ffmpeg per
//! camera, up to `--jobs` segments at once; a video file is the concatenation of whole segments
//! (ffmpeg's concat demuxer, stream copy), rolled before a segment when the file's bytes plus the
//! segment's would reach `--lerobot-video-file-mb`, which is LeRobot's own rule over its
//! per-episode videos. Segments depend only on the episode plan and segment bytes only on their
//! frames, so a single run, any number of shards merged, and any `--jobs` make the same files.

use std::path::{Path, PathBuf};

use super::video::{self, Encoder, VideoOptions};
use super::{At, Version, FPS};
use crate::error::{IoContext, Result};
use crate::model::Shard;
use crate::sink::Written;

/// Frames per segment by default: 1,024 (ffmpeg starts in ~0.2 s; 1,500 segments for
/// task_ABCD_D's annotation episodes).
pub const DEFAULT_FRAMES: u64 = 1024;

/// The segments of episodes with these lengths: `[first, end)` episode ranges.
pub fn segments(lengths: &[u64], min_frames: u64) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let (mut start, mut frames) = (0, 0);
    for (k, &n) in lengths.iter().enumerate() {
        frames += n;
        if frames >= min_frames.max(1) {
            out.push((start, k + 1));
            start = k + 1;
            frames = 0;
        }
    }
    if start < lengths.len() {
        out.push((start, lengths.len()));
    }
    out
}

/// Shard `shard`'s units `[lo, hi)` of units weighing `weights` frames: contiguous, cut at the
/// unit boundary nearest to each shard's equal share of the frames (the lower one on a tie).
pub fn share(weights: &[u64], shard: Shard) -> (usize, usize) {
    let mut starts = Vec::with_capacity(weights.len() + 1);
    let mut at = 0u64;
    for &w in weights {
        starts.push(at);
        at += w;
    }
    let total = at;
    let bound = |k: usize| -> usize {
        if k == 0 {
            return 0;
        }
        if k >= shard.count {
            return weights.len();
        }
        let target = ((k as u128 * total as u128) / shard.count as u128) as u64;
        // the unit boundary (a unit start, or the end) nearest the target
        let i = starts.partition_point(|&p| p < target);
        let above = if i < starts.len() { starts[i] } else { total };
        match i.checked_sub(1) {
            Some(j) if target - starts[j] <= above - target => j,
            _ => i,
        }
    };
    let (lo, hi) = (bound(shard.index), bound(shard.index + 1));
    (lo, hi.max(lo))
}

/// One encoded segment of one camera.
#[derive(Debug, Clone)]
pub struct Encoded {
    pub path: PathBuf,
    pub bytes: u64,
    pub frames: u64,
    /// The segment's index (in v2.1, where a segment is an episode, the episode's).
    pub index: usize,
}

/// Where a segment's file goes: `<dir>/segment-NNNNNN.mp4`.
pub fn segment_path(dir: &Path, index: usize) -> PathBuf {
    dir.join(format!("segment-{index:06}.mp4"))
}

/// A segment's two camera encoders.
pub fn start(
    dirs: &[PathBuf],
    index: usize,
    sizes: &[(u32, u32)],
    o: &VideoOptions,
) -> Result<Vec<Encoder>> {
    dirs.iter()
        .zip(sizes)
        .enumerate()
        .map(|(c, (d, &(w, h)))| {
            crate::fsx::create_dir_all(d)?;
            Encoder::start(&segment_path(d, index), w, h, FPS, o, super::is_depth(c))
        })
        .collect()
}

/// One camera's video files from segments in order: a file takes whole segments and rolls
/// before the one that would bring it to the limit.
pub struct Placer {
    base: PathBuf,
    /// v2.1: no rolling, each segment (an episode) is its own file here: (root, camera key).
    v21: Option<(PathBuf, String)>,
    limit: f64,
    chunks_size: u64,
    /// Segments are moved (a single run's own) or left in place (a shard's, when merging).
    consume: bool,
    at: At,
    parts: Vec<PathBuf>,
    bytes: u64,
    frames: u64,
    pub written: Vec<Written>,
}

impl Placer {
    pub fn new(
        root: &Path,
        key: &str,
        version: Version,
        limit_bytes: f64,
        chunks_size: u64,
        consume: bool,
    ) -> Placer {
        Placer {
            base: root.join("videos").join(key),
            v21: (version == Version::V21).then(|| (root.to_path_buf(), key.to_string())),
            limit: limit_bytes,
            chunks_size,
            consume,
            at: At::default(),
            parts: Vec::new(),
            bytes: 0,
            frames: 0,
            written: Vec::new(),
        }
    }

    /// The segment's file and its first frame's position in it.
    pub fn add(&mut self, seg: &Encoded) -> Result<(At, u64)> {
        if let Some((root, key)) = &self.v21 {
            let dst = super::v21_path(root, seg.index, self.chunks_size, Some(key));
            self.parts.push(seg.path.clone());
            self.frames = seg.frames;
            self.put(&dst)?;
            let at = At {
                chunk: seg.index as u64 / self.chunks_size.max(1),
                file: seg.index as u64,
            };
            return Ok((at, 0));
        }
        if !self.parts.is_empty() && (self.bytes + seg.bytes) as f64 >= self.limit {
            self.close()?;
            self.at = self.at.next(self.chunks_size);
        }
        let placed = (self.at, self.frames);
        self.parts.push(seg.path.clone());
        self.bytes += seg.bytes;
        self.frames += seg.frames;
        Ok(placed)
    }

    /// The open file is complete: its segments joined under its name.
    pub fn close(&mut self) -> Result<()> {
        if self.parts.is_empty() {
            return Ok(());
        }
        let dst = self.at.path(&self.base, "mp4");
        self.put(&dst)
    }

    /// The parts joined under `dst`.
    fn put(&mut self, dst: &Path) -> Result<()> {
        let dst = dst.to_path_buf();
        crate::fsx::create_dir_all(dst.parent().expect("chunk folder"))?;
        if self.parts.len() == 1 {
            let src = &self.parts[0];
            if self.consume {
                std::fs::rename(src, &dst).at(&dst)?;
            } else {
                crate::fsx::link_or_copy(src, &dst)?;
            }
        } else {
            video::concat(&self.parts, &dst)?;
            if self.consume {
                for p in &self.parts {
                    std::fs::remove_file(p).at(p)?;
                }
            }
        }
        self.written.push(Written::of(&dst, self.frames)?);
        self.parts.clear();
        self.bytes = 0;
        self.frames = 0;
        Ok(())
    }

    /// The first file written, for its codec and pixel format.
    pub fn first_file(&self) -> Option<PathBuf> {
        self.written.first().map(|w| PathBuf::from(&w.path))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_hold_at_least_the_minimum_and_cover_every_episode() {
        assert_eq!(segments(&[64, 64, 64, 10], 128), [(0, 2), (2, 4)]);
        assert_eq!(segments(&[5000, 64], 1024), [(0, 1), (1, 2)]);
        assert_eq!(segments(&[], 1024), Vec::<(usize, usize)>::new());
        assert_eq!(segments(&[3, 3], 0), [(0, 1), (1, 2)]);
    }

    /// Shards cover the units once, in order, and balance to within a unit.
    #[test]
    fn shares_are_contiguous_and_balanced() {
        let w = [64u64; 40];
        for n in 1..=9 {
            let mut next = 0;
            for i in 0..n {
                let (lo, hi) = share(&w, Shard { index: i, count: n });
                assert_eq!(lo, next);
                assert!(
                    (hi - lo) as i64 - (40 / n) as i64 <= 1,
                    "{n} {i}: {lo}..{hi}"
                );
                next = hi;
            }
            assert_eq!(next, 40);
        }
        // one giant unit: one shard takes it, the others none
        let got: Vec<_> = (0..3)
            .map(|i| share(&[10, 1000, 10], Shard { index: i, count: 3 }))
            .collect();
        assert_eq!(got.iter().map(|r| r.1 - r.0).sum::<usize>(), 3);
    }
}
