//! `convert`'s flags (the command's usage is in its module doc).

use std::path::PathBuf;

use crate::cli;
use crate::model::BlockOrder;
use crate::pipeline::shard;
use crate::schema::{DiffDirection, ObsSchema};
use crate::sink::{lerobot, mcap as mcap_sink};
use crate::source::DEFAULT_LANG;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Target {
    Parquet,
    Mcap,
    /// LeRobot v3.0 datasets, OUT/lerobot/<split> (docs/lerobot.md)
    Lerobot,
    /// CALVIN's own npz layout, OUT/calvin/<split>, whole or a selection (docs/calvin-out.md)
    Calvin,
    /// An RLDS dataset (TFDS builder directory), OUT/rlds/calvin/1.0.0 (docs/rlds.md)
    Rlds,
}

/// Convert a CALVIN dataset (folder or zip archive, or our Parquet or MCAP) to MCAP, Parquet and LeRobot datasets.
#[derive(clap::Args)]
pub struct Args {
    #[arg(help = crate::cli::DATASET_HELP)]
    pub dataset: PathBuf,
    /// Output folder (refused if it holds an earlier convert's output, unless --force)
    #[arg(long)]
    pub out: PathBuf,
    /// Output formats
    #[arg(long, value_delimiter = ',', default_value = "parquet,mcap")]
    pub to: Vec<Target>,
    /// Splits to convert (default: all present)
    #[arg(long, value_delimiter = ',')]
    pub splits: Vec<String>,
    /// Observation columns: ro (15), so (24, with scene diffs) or rso (both)
    #[arg(long, value_enum, default_value = "rso")]
    pub schema: ObsSchema,
    /// Block columns by colour (default) or in CALVIN's raw per-scene slot order
    #[arg(long, value_enum, default_value = "colour")]
    pub block_order: BlockOrder,
    /// Scene-diff convention of the diff columns: backward (diff_*, sdiff_*) or forward (fdiff_*, fsdiff_*)
    #[arg(long, value_enum, default_value = "backward")]
    pub scene_diff: DiffDirection,
    /// Language folder for annotations.parquet (lang_annotations or lang_<model>)
    #[arg(long, default_value = DEFAULT_LANG)]
    pub lang_folder: String,
    /// calvin: the npz members to keep (default: every member, frames copied whole)
    #[arg(long, value_delimiter = ',')]
    pub keys: Vec<String>,
    /// calvin: every frame, or only the frames inside a language annotation of --lang-folder
    #[arg(long, value_enum, default_value = "all")]
    pub frames: crate::sink::calvin::Frames,
    /// calvin: the scenes to keep, A,B,C,D (scene D is validation's; default: all)
    #[arg(long, value_delimiter = ',', value_parser = parse_scene)]
    pub scenes: Vec<crate::model::Scene>,
    /// calvin: a selection that keeps no frame writes an empty output instead of an error
    #[arg(long)]
    pub allow_empty: bool,
    /// Rows per Parquet row group (8192: measured fastest and a third of the memory of 65536)
    #[arg(long, default_value_t = 8192)]
    pub row_group_rows: usize,
    /// Rows per frames file before a new part starts
    #[arg(long, default_value_t = 1 << 20)]
    pub rows_per_file: u64,
    /// MCAP and LeRobot: camera images (raw; LeRobot: videos) or state only (none)
    #[arg(long, value_enum, default_value = "raw")]
    pub images: mcap_sink::Images,
    /// MCAP: also the two DIGIT tactile sensors (rgb and depth)
    #[arg(long)]
    pub tactile: bool,
    /// MCAP: at most this many frames per file (default 5000, ~3 min; viewers hold a whole file
    /// in memory, and shards can only be cut where a file starts); 0: one file per recording
    #[arg(long)]
    pub mcap_max_frames: Option<u64>,
    /// MCAP: chunk compression (docs/BENCHMARKS.md compares them)
    #[arg(long, value_enum, default_value = "zstd")]
    pub mcap_compression: mcap_sink::Compression,
    /// MCAP: zstd level, 1 (fastest) to 19 (smallest); 0: calvin-tool's default, level 1 with the
    /// whole 8 MiB chunk as window and a larger hash table (smaller than level 3 on CALVIN's images,
    /// and faster; docs/mcap.md)
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u32).range(0..=19))]
    pub mcap_zstd_level: u32,
    /// LeRobot: one episode per language annotation, or per CALVIN recording (every frame)
    #[arg(long, value_enum, default_value = "annotations")]
    pub lerobot_episodes: lerobot::episodes::Layout,
    /// LeRobot: an annotation's task text, the instruction or CALVIN's task name
    #[arg(long, value_enum, default_value = "instruction")]
    pub lerobot_task: lerobot::episodes::TaskText,
    /// LeRobot: the `action` feature, CALVIN's rel_actions (relative) or actions (absolute)
    #[arg(long, value_enum, default_value = "relative")]
    pub lerobot_action: lerobot::Action,
    /// RLDS: one episode per language annotation, or per CALVIN recording (every frame)
    #[arg(long, value_enum, default_value = "annotations")]
    pub rlds_episodes: lerobot::episodes::Layout,
    /// RLDS, recordings layout: a recording becomes episodes of at most this many steps (an
    /// episode is one tf.train.Example, which protobuf caps at 2 GB: ~36,000 steps); 0: whole
    #[arg(long, default_value_t = 1000)]
    pub rlds_max_steps: u64,
    /// RLDS: a split's TFRecord files roll at about this many MB (TFDS writes shards of 64 MB to 1 GB)
    #[arg(long, default_value_t = 256.0, value_parser = cli::positive_f64)]
    pub rlds_shard_mb: f64,
    /// RLDS: camera images as PNG (lossless) or JPEG (quality 95, as TFDS writes JPEG; lossy)
    #[arg(long, value_enum, default_value = "png")]
    pub rlds_image_format: crate::sink::rlds::ImageFormat,
    /// RLDS: PNG compression of the camera images (lossless at every level)
    #[arg(long, value_enum, default_value = "fast")]
    pub rlds_png: crate::sink::rlds::Png,
    /// LeRobot: files per chunk folder (LeRobot's default)
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..))]
    pub lerobot_chunk_size: u64,
    /// LeRobot: data (and episodes) Parquet files roll at about this many MB (LeRobot's default)
    #[arg(long, default_value_t = 100.0, value_parser = cli::positive_f64)]
    pub lerobot_data_file_mb: f64,
    /// LeRobot: video files roll at about this many MB (LeRobot's default)
    #[arg(long, default_value_t = 200.0, value_parser = cli::positive_f64)]
    pub lerobot_video_file_mb: f64,
    /// LeRobot videos: ffmpeg encoder (LeRobot's default libsvtav1, AV1; libx264rgb with
    /// --video-crf 0 --video-pix-fmt rgb24 is lossless)
    #[arg(long, default_value = "libsvtav1")]
    pub video_codec: String,
    /// LeRobot videos: pixel format of the encoded stream
    #[arg(long, default_value = "yuv420p")]
    pub video_pix_fmt: String,
    /// LeRobot videos: constant rate factor (quality; lower is better, 0 lossless for x264)
    #[arg(long, default_value_t = 30)]
    pub video_crf: u32,
    /// LeRobot videos: a keyframe every this many frames (LeRobot: 2, for fast random access)
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..))]
    pub video_gop: u32,
    /// LeRobot videos: encoder preset (default: 12 for libsvtav1, as LeRobot; ffmpeg's otherwise)
    #[arg(long)]
    pub video_preset: Option<String>,
    /// LeRobot videos: consecutive episodes are encoded together in segments of at least this
    /// many frames (the unit of parallel encoding, of shards and of a video file's roll)
    #[arg(long, default_value_t = crate::sink::lerobot::segments::DEFAULT_FRAMES,
          value_parser = clap::value_parser!(u64).range(1..))]
    pub lerobot_segment_frames: u64,
    /// LeRobot: the dataset layout, v3.0 (lerobot 0.4+) or v2.1 (lerobot 0.3.3: a file per
    /// episode; what openpi and GR00T pipelines load)
    #[arg(long, default_value = "3.0")]
    pub lerobot_version: crate::sink::lerobot::Version,
    /// LeRobot: the depth cameras too, as upstream LeRobot stores depth (12-bit log codes,
    /// HEVC lossless, no B-frames, depth_unit m). Read as metres by lerobot 0.6 and later only:
    /// 0.4.4 and older load them as [3, H, W] images in [0, 1], not metres (docs/lerobot.md)
    #[arg(long)]
    pub depth: bool,
    /// LeRobot videos: segments encoded at once, one ffmpeg per camera each (0: one per core);
    /// the output is the same for any value
    #[arg(long, default_value_t = 0)]
    pub jobs: usize,
    /// Replace the files an earlier convert wrote into OUT (per its manifest; other files are
    /// never touched), once the new output is complete
    #[arg(long)]
    pub force: bool,
    /// Leave out missing or corrupt frames, cutting each recording around them, and list them in
    /// OUT/problems.json (without it the first bad frame is an error)
    #[arg(long)]
    pub skip_bad: bool,
    #[arg(long, value_name = "N", value_parser = cli::positive, help = shard::NUM_SHARDS_HELP)]
    pub num_shards: Option<usize>,
    /// Which shard this run writes, 0..N-1 (with --num-shards)
    #[arg(long, value_name = "I")]
    pub shard_index: Option<usize>,
    /// No progress bar, no summary line
    #[arg(long, short)]
    pub quiet: bool,
}

fn parse_scene(s: &str) -> Result<crate::model::Scene, String> {
    crate::model::Scene::from_calvin(s.trim())
        .ok_or_else(|| format!("{s:?} is not a CALVIN scene (A, B, C or D)"))
}
