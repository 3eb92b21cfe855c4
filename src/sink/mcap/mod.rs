//! MCAP recordings for Foxglove and Rerun, and as calvin-tool's interchange format.
//!
//! One file per CALVIN recording (or per slice of `--mcap-max-frames`). Written with the `mcap`
//! crate: zstd chunks, full summary and indexes, `finish()` called and checked, under a temporary
//! name renamed when complete. Everything needed to rebuild the frame model is in the file:
//! a `calvin.recording` Metadata record (split, scene, episode, ranges), `calvin.annotations`
//! (every annotation starting in the file, embeddings included), the four state vectors as
//! `sensor_msgs/msg/JointState`, and the split's task embeddings as an attachment. Metadata and
//! attachments come first, so a reader learns the layout without inflating a chunk.

//!
//! `channels` registers the topics and their schemas, `messages` encodes a frame's messages
//! (state, cameras, tactile, scene, annotations), `file` writes one file: its header records,
//! then the frames read, encoded and written in order.

mod channels;
mod file;
mod messages;

pub use file::{slice_ranges, write_slice, Slice};
pub use messages::{annotation_json, npz_keys};

use super::Written;
use crate::error::Result;
use crate::model::BlockOrder;
use crate::source::calvin::npz::Key;
use crate::source::{FrameStore, Split};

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
    /// zstd level; 0 = calvin-tool's default (`file::zstd_setting`)
    pub zstd_level: u32,
    pub tactile: bool,
    pub block_order: BlockOrder,
    pub lang_folder: String,
    pub source: String,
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
