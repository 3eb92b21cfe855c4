//! `calvin-tool convert DATASET --out OUT [--to parquet,mcap] [--splits training,validation]
//!  [--schema ro|so|rso] [--block-order colour|raw] [--lang-folder lang_annotations]
//!  [--images raw|none] [--tactile] [--mcap-max-frames N] [--mcap-compression zstd|lz4|none]
//!  [--lerobot-episodes annotations|recordings] [--lerobot-task instruction|name]
//!  [--rlds-episodes annotations|recordings] [--rlds-shard-mb MB] [--rlds-png fast|balanced|high]
//!  [--rlds-image-format png|jpeg] [--rlds-max-steps N]
//!  [--lerobot-action relative|absolute] [--lerobot-version 3.0|2.1] [--lerobot-segment-frames N]
//!  [--jobs N] [--video-codec C --video-crf N --video-pix-fmt F ...] [--num-shards N --shard-index I]`
//!
//! DATASET is a CALVIN root or split folder, or our MCAP (a file or a folder of them). Writes:
//! - `mcap/<split>/episode_<first>_<last>.mcap`: one file per recording (or slice), for Foxglove
//!   and Rerun, and as the interchange format (docs/mcap.md)
//! - `parquet/frames/split=<split>/part-NNNNN.parquet`: one row per frame, (episode, frame) order
//! - `parquet/episodes.parquet`, `parquet/annotations.parquet`, `parquet/task_embeddings.parquet`
//! - `lerobot/<split>/`: a LeRobot v3.0 (or v2.1) dataset per split (`--to lerobot`, docs/lerobot.md)
//! - `rlds/calvin/1.0.0/`: an RLDS dataset, a TFDS builder directory (`--to rlds`, docs/rlds.md)
//! - `manifest.json`: source, splits, counts, conventions, every file written (written last)
//!
//! This module parses the flags into sinks and calls the convert pipeline
//! (`crate::pipeline::convert`), which reads, orders, writes and commits. For Parquet only the
//! four state members of each npz are inflated. See docs/parquet.md for every table and column.

use std::process::ExitCode;

use serde_json::{json, Map, Value};

use crate::error::{Error, Result};
use crate::source::ReadOptions;

mod args;
use crate::pipeline::convert::{self as pipeline, Request};
use crate::sink::{calvin, lerobot, mcap as mcap_sink, parquet as pq, rlds, Sink};
pub use args::{Args, Target};

pub fn run(a: Args, read: &ReadOptions) -> Result<ExitCode> {
    if a.row_group_rows == 0 || a.rows_per_file == 0 {
        return Err(Error::msg(
            "--row-group-rows and --rows-per-file must be positive",
        ));
    }
    let has = |t: Target| a.to.contains(&t);
    if a.tactile && !has(Target::Mcap) {
        return Err(Error::msg(
            "--tactile is for MCAP: the LeRobot export leaves tactile images out (depth cameras: --depth; docs/lerobot.md)",
        ));
    }
    if a.depth {
        if !has(Target::Lerobot) || a.images != mcap_sink::Images::Raw {
            return Err(Error::msg(
                "--depth adds the depth cameras to a LeRobot export with videos: use it with --to lerobot and without --images none",
            ));
        }
        if a.lerobot_version == lerobot::Version::V21 {
            return Err(Error::msg(
                "--depth needs --lerobot-version 3.0: LeRobot reads depth from 0.6 on, which reads only v3.0",
            ));
        }
    }
    let selects = !a.keys.is_empty()
        || a.frames != calvin::Frames::All
        || !a.scenes.is_empty()
        || a.allow_empty;
    if selects && !has(Target::Calvin) {
        return Err(Error::msg(
            "--keys, --frames, --scenes and --allow-empty select what --to calvin writes: add --to calvin (the other outputs take --splits only)",
        ));
    }
    let video = (has(Target::Lerobot) && a.images == mcap_sink::Images::Raw).then(|| {
        lerobot::video::VideoOptions {
            codec: a.video_codec.clone(),
            pix_fmt: a.video_pix_fmt.clone(),
            crf: a.video_crf,
            gop: a.video_gop,
            preset: a.video_preset.clone(),
        }
    });
    if video.is_some() {
        lerobot::video::check_ffmpeg()?;
    }
    // Each split goes to MCAP, LeRobot, then Parquet (the manifest lists files in that order).
    let mut sinks: Vec<Box<dyn Sink>> = Vec::new();
    if has(Target::Mcap) {
        sinks.push(Box::new(mcap_sink::McapSink {
            opts: mcap_sink::Options {
                images: a.images,
                compression: a.mcap_compression,
                zstd_level: a.mcap_zstd_level,
                tactile: a.tactile,
                block_order: a.block_order,
                lang_folder: a.lang_folder.clone(),
                source: String::new(),
            },
            max: mcap_max(&a),
        }));
    }
    if has(Target::Lerobot) {
        sinks.push(Box::new(lerobot::LerobotSink {
            opts: lerobot::Options {
                layout: a.lerobot_episodes,
                task_text: a.lerobot_task,
                action: a.lerobot_action,
                video,
                lang_folder: a.lang_folder.clone(),
                chunks_size: a.lerobot_chunk_size,
                data_files_size_in_mb: a.lerobot_data_file_mb,
                video_files_size_in_mb: a.lerobot_video_file_mb,
                segment_frames: a.lerobot_segment_frames,
                version: a.lerobot_version,
                depth: a.depth,
                jobs: match a.jobs {
                    0 => rayon::current_num_threads(),
                    n => n,
                },
                source: String::new(),
            },
        }));
    }
    if has(Target::Calvin) {
        let mut keys: Vec<String> = Vec::new();
        for k in &a.keys {
            let k = k.trim().trim_end_matches(".npy").to_string();
            if k.is_empty() {
                return Err(Error::msg("--keys: an empty key name"));
            }
            if !keys.contains(&k) {
                keys.push(k);
            }
        }
        let mut scenes = a.scenes.clone();
        scenes.sort();
        scenes.dedup();
        sinks.push(Box::new(calvin::CalvinSink::new(calvin::Options {
            keys,
            frames: a.frames,
            lang_folder: a.lang_folder.clone(),
            scenes,
            allow_empty: a.allow_empty,
        })));
    }
    if has(Target::Rlds) {
        sinks.push(Box::new(rlds::RldsSink::new(rlds::Options {
            layout: a.rlds_episodes,
            lang_folder: a.lang_folder.clone(),
            shard_bytes: (a.rlds_shard_mb * (1u64 << 20) as f64) as u64,
            png: a.rlds_png,
            image_format: a.rlds_image_format,
            max_steps: a.rlds_max_steps,
        })));
    }
    if has(Target::Parquet) {
        sinks.push(Box::new(pq::ParquetSink {
            layout: pq::FrameLayout {
                obs: a.schema,
                order: a.block_order,
                diff: a.scene_diff,
            },
            row_group_rows: a.row_group_rows,
            rows_per_file: a.rows_per_file,
            lang_folder: a.lang_folder.clone(),
        }));
    }
    let mut options = Map::new();
    options.insert("outputs".into(), json!(targets(&a)));
    options.insert("schema".into(), json!(a.schema.name()));
    options.insert("block_order".into(), json!(a.block_order));
    options.insert("lang_folder".into(), json!(a.lang_folder));
    options.insert("scene_diff".into(), json!(a.scene_diff));
    options.insert("mcap_max_frames".into(), json!(mcap_max(&a)));
    let identity = fingerprint(&a);
    let req = Request {
        dataset: a.dataset,
        out: a.out,
        splits: a.splits,
        lang_folder: a.lang_folder,
        skip_bad: a.skip_bad,
        num_shards: a.num_shards,
        shard_index: a.shard_index,
        force: a.force,
        quiet: a.quiet,
        read: read.clone(),
        identity: Box::new(move |source| {
            let mut v = identity.clone();
            v["source"] = json!(source);
            v
        }),
        options,
    };
    pipeline::run(&req, sinks)?;
    Ok(ExitCode::SUCCESS)
}

/// MCAP files at most this long by default: ~3 minutes of play, ~250 MB with images; bounded
/// files for viewers, and places where a shard may be cut (docs/cluster.md).
pub const MCAP_MAX_FRAMES: u64 = 5000;

/// `--mcap-max-frames`: the default when not given, `0` for one file per recording.
fn mcap_max(a: &Args) -> Option<u64> {
    match a.mcap_max_frames {
        None => Some(MCAP_MAX_FRAMES),
        Some(0) => None,
        Some(n) => Some(n),
    }
}

fn targets(a: &Args) -> Vec<String> {
    a.to.iter()
        .map(|t| format!("{t:?}").to_lowercase())
        .collect()
}

/// Everything that makes two shards parts of the same run: the source (filled in by the
/// pipeline), its frames, and every option that changes a byte of the output.
fn fingerprint(a: &Args) -> Value {
    json!({
        "command": "convert",
        "version": env!("CARGO_PKG_VERSION"),
        "source": "",
        "to": targets(a),
        "schema": a.schema.name(),
        "block_order": a.block_order,
        "scene_diff": a.scene_diff,
        "lang_folder": a.lang_folder,
        "row_group_rows": a.row_group_rows,
        "rows_per_file": a.rows_per_file,
        "images": format!("{:?}", a.images).to_lowercase(),
        "tactile": a.tactile,
        "mcap_max_frames": mcap_max(a),
        "calvin": [&a.keys, a.frames, a.scenes.iter().map(|s| s.letter()).collect::<Vec<_>>(), a.allow_empty],
        "mcap_compression": format!("{:?}", a.mcap_compression).to_lowercase(),
        "mcap_zstd_level": a.mcap_zstd_level,
        "rlds": [a.rlds_episodes, a.rlds_shard_mb, a.rlds_png, a.rlds_image_format, a.rlds_max_steps],
        "lerobot": {
            "episodes": a.lerobot_episodes,
            "task": a.lerobot_task,
            "action": a.lerobot_action,
            "chunk_size": a.lerobot_chunk_size,
            "data_file_mb": a.lerobot_data_file_mb,
            "video_file_mb": a.lerobot_video_file_mb,
            "segment_frames": a.lerobot_segment_frames,
            "version": a.lerobot_version,
            "depth": a.depth,
            "video": [&a.video_codec, &a.video_pix_fmt, a.video_crf, a.video_gop, &a.video_preset],
        },
    })
}
