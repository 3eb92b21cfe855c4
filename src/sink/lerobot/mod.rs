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
mod encode;
pub mod episodes;
mod features;
mod layout;
pub mod merge;
mod meta;
mod read;
pub mod segments;
pub mod stats;
mod tables;
mod totals;
pub mod video;
mod writer;

use std::path::Path;
use std::sync::Arc;

use arrow::array::{ArrayRef, FixedSizeListArray, Float32Array};
use arrow::datatypes::DataType;
use serde_json::Value;

use crate::error::Result;
use crate::model::Shard;
use crate::sink::Written;
use crate::source::calvin::npz::{self, Key};
use crate::source::Split;
use encode::*;
use episodes::{Layout, TaskText};
use features::*;
use layout::*;
use meta::*;
use read::*;
use totals::*;
use video::VideoOptions;
use writer::*;

pub use features::{cameras, is_depth, CAMERAS, VIDEOS};
pub use layout::{v21_path, At, Version};
pub use read::read_images;

pub const CODEBASE_VERSION: &str = "v3.0";

pub const FPS: u32 = 30;
pub const ROBOT_TYPE: &str = "franka";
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
    use serde_json::json;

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
