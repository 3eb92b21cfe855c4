//! Where files go: the v3.0 chunk/file numbering (data files rolled at a size), v2.1's per-episode paths.

use std::path::{Path, PathBuf};

use arrow::datatypes::SchemaRef;

use crate::error::Result;
use crate::sink::parquet::TableWriter;
use crate::sink::Written;

/// `--lerobot-version`: the layout LeRobot reads. v3.0 (lerobot 0.4 and later) keeps many episodes
/// per file; v2.1 (lerobot 0.3.3, what openpi and GR00T pipelines load) one file per episode.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
pub enum Version {
    #[value(name = "3.0")]
    #[serde(rename = "v3.0")]
    V30,
    #[value(name = "2.1")]
    #[serde(rename = "v2.1")]
    V21,
}

impl Version {
    pub fn codebase(self) -> &'static str {
        match self {
            Version::V30 => "v3.0",
            Version::V21 => "v2.1",
        }
    }
}

/// v2.1's paths (lerobot 0.3.3 `DEFAULT_PARQUET_PATH`, `DEFAULT_VIDEO_PATH`).
pub(super) const V21_DATA: &str =
    "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet";
pub(super) const V21_VIDEO: &str =
    "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4";

/// v2.1's file of episode `e` below `root`: `data/chunk-CCC/episode_EEEEEE.parquet`, or a
/// camera's `videos/chunk-CCC/<key>/episode_EEEEEE.mp4`.
pub fn v21_path(root: &Path, e: usize, chunks_size: u64, video_key: Option<&str>) -> PathBuf {
    let chunk = format!("chunk-{:03}", e as u64 / chunks_size.max(1));
    match video_key {
        None => root
            .join("data")
            .join(chunk)
            .join(format!("episode_{e:06}.parquet")),
        Some(k) => root
            .join("videos")
            .join(chunk)
            .join(k)
            .join(format!("episode_{e:06}.mp4")),
    }
}
pub(super) const CHUNK_FILE: &str = "chunk-{chunk_index:03d}/file-{file_index:03d}";

/// `(chunk, file)` of a rolled file series.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct At {
    pub(super) chunk: u64,
    pub(super) file: u64,
}

impl At {
    pub(super) fn next(self, chunks_size: u64) -> At {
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

    pub(super) fn path(self, base: &Path, ext: &str) -> PathBuf {
        base.join(format!("chunk-{:03}", self.chunk))
            .join(format!("file-{:03}.{ext}", self.file))
    }
}

/// The file number `n` of a rolled series as `(chunk, file)`.
pub(super) fn nth(n: u64, chunks_size: u64) -> At {
    At {
        chunk: n / chunks_size.max(1),
        file: n % chunks_size.max(1),
    }
}

/// The data file of every episode: a file rolls before the episode that would take it past
/// `max_rows` (LeRobot's rule), so it depends on the episode lengths alone and a shard knows
/// where each of its episodes goes.
pub(super) fn data_files_of(lengths: &[u64], max_rows: u64, chunks_size: u64) -> Vec<At> {
    let (mut n, mut rows) = (0u64, 0u64);
    lengths
        .iter()
        .enumerate()
        .map(|(k, &len)| {
            if k > 0 && rows + len > max_rows {
                n += 1;
                rows = 0;
            }
            rows += len;
            nth(n, chunks_size)
        })
        .collect()
}

/// The data files; a shard writes its rows of each file it touches under the file's name.
pub(super) struct DataFiles {
    pub(super) base: PathBuf,
    pub(super) schema: SchemaRef,
    /// Each episode's file (v3.0: rolled; v2.1: its own, numbered by the episode).
    pub(super) at: Vec<At>,
    pub(super) v21: Option<u64>,
    pub(super) open: Option<(At, TableWriter)>,
    pub(super) written: Vec<Written>,
}

impl DataFiles {
    pub(super) fn start_episode(&mut self, e: usize) -> Result<At> {
        let at = self.at[e];
        if self.open.as_ref().is_some_and(|(a, _)| *a != at) {
            let (_, w) = self.open.take().expect("open");
            self.written.push(w.finish()?);
        }
        if self.open.is_none() {
            let p = match self.v21 {
                Some(chunks) => v21_path(
                    self.base.parent().expect("root"),
                    at.file as usize,
                    chunks,
                    None,
                ),
                None => at.path(&self.base, "parquet"),
            };
            let dir = p.parent().expect("chunk folder");
            crate::fsx::create_dir_all(dir)?;
            self.open = Some((at, TableWriter::create(&p, self.schema.clone(), 1 << 16)?));
        }
        Ok(at)
    }

    pub(super) fn writer(&mut self) -> &mut TableWriter {
        &mut self.open.as_mut().expect("open").1
    }

    pub(super) fn finish(mut self) -> Result<Vec<Written>> {
        if let Some((_, w)) = self.open.take() {
            self.written.push(w.finish()?);
        }
        Ok(self.written)
    }
}
