//! `calvin-tool convert DATASET --out OUT [--to parquet,mcap] [--splits training,validation]
//!  [--schema ro|so|rso] [--block-order colour|raw] [--lang-folder lang_annotations]
//!  [--images raw|none] [--tactile] [--mcap-max-frames N] [--mcap-compression zstd|lz4|none]
//!  [--lerobot-episodes annotations|recordings] [--lerobot-task instruction|name]
//!  [--lerobot-action relative|absolute] [--video-codec C --video-crf N --video-pix-fmt F ...]
//!  [--num-shards N --shard-index I]`
//!
//! DATASET is a CALVIN root or split folder, or our MCAP (a file or a folder of them). Writes:
//! - `mcap/<split>/episode_<first>_<last>.mcap`: one file per recording (or slice), for Foxglove
//!   and Rerun, and as the interchange format (docs/mcap.md)
//! - `parquet/frames/split=<split>/part-NNNNN.parquet`: one row per frame, (episode, frame) order
//! - `parquet/episodes.parquet`, `parquet/annotations.parquet`, `parquet/task_embeddings.parquet`
//! - `lerobot/<split>/`: a LeRobot v3.0 dataset per split (`--to lerobot`, docs/lerobot.md)
//! - `manifest.json`: source, splits, counts, conventions, every file written (written last)
//!
//! For Parquet only the four state members of each npz are inflated; frames are read in parallel
//! and written in order, a bounded chunk at a time. Every file is written under a hidden temporary
//! name and renamed when complete. See docs/parquet.md for every table and column.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use serde_json::json;

use crate::cli;
use crate::derive::features;
use crate::derive::features::WIDTH;
use crate::error::{Error, IoContext, Result};
use crate::model::{conventions, BlockOrder, Episode, Frame};
use crate::pipeline::shard::{self, Cuts, Piece, Plan};
use crate::pipeline::CONVERT as SPEC;
use crate::progress;
use crate::schema::{DiffDirection, ObsSchema};
use crate::sink::output::Output;
use crate::sink::{lerobot, mcap as mcap_sink, parquet as pq, Written};
use crate::source::calvin::npz;
use crate::source::{Dataset, FrameStore, Split, DEFAULT_LANG};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Target {
    Parquet,
    Mcap,
    /// LeRobot v3.0 datasets, OUT/lerobot/<split> (docs/lerobot.md)
    Lerobot,
}

/// Convert CALVIN npz episodes (or our MCAP) to MCAP and Parquet.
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
    /// MCAP: zstd level, 1 (fastest) to 19 (smallest); 0 is zstd's default (3)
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

pub fn run(a: Args) -> Result<ExitCode> {
    if a.row_group_rows == 0 || a.rows_per_file == 0 {
        return Err(Error::msg(
            "--row-group-rows and --rows-per-file must be positive",
        ));
    }
    let (to_parquet, to_mcap, to_lerobot) = (
        a.to.contains(&Target::Parquet),
        a.to.contains(&Target::Mcap),
        a.to.contains(&Target::Lerobot),
    );
    let lerobot_videos = to_lerobot && a.images == mcap_sink::Images::Raw;
    if a.tactile && !to_mcap {
        return Err(Error::msg(
            "--tactile is for MCAP: the LeRobot export leaves depth and tactile images out (docs/lerobot.md)",
        ));
    }
    if to_lerobot && a.num_shards.is_some() {
        return Err(Error::msg(
            "--to lerobot does not shard yet: run it without --num-shards (LeRobot's episode and \
             frame indices run across the whole dataset)",
        ));
    }
    let video = lerobot_videos.then(|| lerobot::video::VideoOptions {
        codec: a.video_codec.clone(),
        pix_fmt: a.video_pix_fmt.clone(),
        crf: a.video_crf,
        gop: a.video_gop,
        preset: a.video_preset.clone(),
    });
    if video.is_some() {
        lerobot::video::check_ffmpeg()?;
    }
    let shard = shard::from_args(a.num_shards, a.shard_index, a.skip_bad)?;
    let mut keys = if to_mcap {
        mcap_sink::npz_keys(a.images, a.tactile)
    } else {
        npz::STATE.to_vec()
    };
    if lerobot_videos {
        for (_, k) in lerobot::CAMERAS {
            if !keys.iter().any(|x| x.name == k.name) {
                keys.push(k);
            }
        }
    }
    refuse_out_inside(&a.dataset, &a.out)?;
    let (ds, problems) = Dataset::open_frames(&a.dataset, a.skip_bad, &keys, a.quiet)?;
    let splits = ds.select(&a.splits)?;
    if a.lang_folder != DEFAULT_LANG
        && !splits
            .iter()
            .any(|s| s.lang_folder(&a.lang_folder).is_some())
    {
        return Err(Error::new(
            &ds.root,
            format!("no split has a {} folder", a.lang_folder),
        ));
    }
    cli::warn_notes(&splits);
    // Converting OUT/mcap (or OUT/parquet) into the same OUT with --force would replace the very
    // files being read, once the run succeeds: refuse before reading a frame.
    if a.force {
        if let (Ok(src), Ok(dst)) = (ds.root.canonicalize(), a.out.canonicalize()) {
            if SPEC.owns.iter().any(|o| src.starts_with(dst.join(o))) {
                return Err(Error::new(
                    &a.dataset,
                    "is part of OUT's own convert output, which --force replaces: choose another --out",
                ));
            }
        }
    }
    let source = std::fs::canonicalize(&ds.root)
        .unwrap_or(ds.root.clone())
        .display()
        .to_string();
    // A shard cuts the frames where every requested output may be cut: MCAP files are whole.
    let plan = shard.map(|sh| {
        let cuts = if to_mcap {
            // Positions (frames laid end to end) where each file starts.
            let mut at = Vec::new();
            let mut base = 0;
            for ep in splits.iter().flat_map(|s| s.episodes.iter()) {
                for (f, _) in mcap_sink::slice_ranges(ep, mcap_max(&a)) {
                    at.push(base + f - ep.start);
                }
                base += ep.len();
            }
            Cuts::At(at)
        } else {
            Cuts::Anywhere
        };
        Plan::new(&splits, sh, &cuts)
    });
    if let Some(p) = &plan {
        if to_mcap {
            warn_unbalanced(p, mcap_max(&a));
        }
    }
    let run = fingerprint(&a, &source);
    let Some((out_dir, shard_doc)) =
        shard::target(&a.out, plan.as_ref(), &splits, run, SPEC.manifest, a.force)
    else {
        return Ok(ExitCode::SUCCESS);
    };
    let mut out = Output::begin(&out_dir, SPEC, a.force)?;
    // --force replaces what this run writes; an earlier run's other targets stay.
    let targets: Vec<&str> =
        a.to.iter()
            .map(|t| match t {
                Target::Parquet => "parquet",
                Target::Mcap => "mcap",
                Target::Lerobot => "lerobot",
            })
            .chain(["problems.json"])
            .collect();
    out.replace_only(&targets);
    let dir = out.dir();
    let pq_dir = dir.join("parquet");
    let mut written: Vec<Written> = Vec::new();
    let mut counts = serde_json::Map::new();

    for (k, s) in splits.iter().enumerate() {
        // This run's frames of the split: whole episodes, or the shard's pieces of them.
        let pieces = shard::pieces(plan.as_ref(), k, s);
        let n_frames: u64 = pieces.iter().map(|p| p.last - p.first + 1).sum();
        counts.insert(
            s.name.clone(),
            json!({"frames": s.frame_count(), "episodes": s.episodes.len(),
                   "annotations": s.lang_folder(&a.lang_folder).map_or(0, |l| l.annotations.len())}),
        );
        if to_mcap {
            written.extend(write_mcap(&a, s, &pieces, &source, &out)?);
        }
        if to_lerobot {
            written.extend(write_lerobot(&a, s, &source, &out, video.clone())?);
        }
        if !to_parquet {
            continue;
        }
        let fdir = pq_dir.join("frames").join(format!("split={}", s.name));
        let layout = pq::FrameLayout {
            obs: a.schema,
            order: a.block_order,
            diff: a.scene_diff,
        };
        let mut w =
            pq::FramesWriter::new(&fdir, &s.name, layout, a.row_group_rows, a.rows_per_file)?;
        let pb = progress::bar(n_frames, &format!("{} parquet", s.name), a.quiet);
        pipelined_rows(
            s,
            &pieces,
            PIPE_CHUNK,
            a.block_order,
            a.scene_diff,
            |ep, frames, rows| {
                let ids: Vec<u64> = frames.iter().map(|f| f.frame).collect();
                w.push_rows(ep.scene, ep.index, &ids, rows, a.schema)?;
                pb.inc(frames.len() as u64);
                Ok(())
            },
        )?;
        pb.finish_and_clear();
        written.extend(w.finish()?);
    }
    if to_parquet {
        crate::fsx::create_dir_all(&pq_dir)?;
        let eps: Vec<_> = splits.iter().flat_map(|s| s.episodes.iter()).collect();
        written.push(pq::write_table(
            &pq_dir.join("episodes.parquet"),
            pq::episodes_batch(&eps)?,
        )?);
        let anns: Vec<_> = splits
            .iter()
            .filter_map(|s| s.lang_folder(&a.lang_folder))
            .flat_map(|l| l.annotations.iter())
            .collect();
        written.push(pq::write_table(
            &pq_dir.join("annotations.parquet"),
            pq::annotations_batch(&anns)?,
        )?);
        if let Some((dim, rows)) = splits
            .iter()
            .filter_map(|s| s.lang_folder(&a.lang_folder))
            .find_map(|l| l.task_embeddings.as_ref())
        {
            let b = pq::task_embeddings_batch(&a.lang_folder, *dim, rows)?;
            written.push(pq::write_table(&pq_dir.join("task_embeddings.parquet"), b)?);
        }
    }
    if a.skip_bad {
        written.push(cli::write_problems(&dir.join("problems.json"), &problems)?);
    }

    let rel = |w: &Written| json!({"path": out.rel(Path::new(&w.path)), "rows": w.rows, "bytes": w.bytes});
    let source_format = match splits.first().map(|s| &s.store) {
        Some(FrameStore::Mcap(_)) => "calvin-tool-mcap",
        Some(FrameStore::Parquet(_)) => "calvin-tool-parquet",
        _ => "calvin-npz",
    };
    let manifest = json!({
        "tool": "calvin-tool",
        "version": env!("CARGO_PKG_VERSION"),
        "source": source,
        "source_format": source_format,
        "splits": splits.iter().map(|s| s.name.as_str()).collect::<Vec<_>>(),
        "counts": counts,
        "outputs": a.to.iter().map(|t| format!("{t:?}").to_lowercase()).collect::<Vec<_>>(),
        "schema": a.schema.name(),
        "block_order": a.block_order,
        "lang_folder": a.lang_folder,
        "scene_diff": a.scene_diff,
        "mcap_max_frames": mcap_max(&a),
        "skip_bad": a.skip_bad,
        "problems": problems,
        "conventions": conventions(),
        "files": written.iter().map(rel).collect::<Vec<_>>(),
    });
    let mut manifest = manifest;
    if to_lerobot {
        manifest["lerobot"] = json!({
            "codebase_version": lerobot::CODEBASE_VERSION,
            "episodes": a.lerobot_episodes,
            "task_text": a.lerobot_task,
            "action": a.lerobot_action,
            "videos": video,
        });
    }
    if let Some(doc) = shard_doc {
        manifest["shard"] = doc;
    }
    out.write_manifest(SPEC.manifest, manifest)?;
    out.commit()?;
    let frames: u64 = match &plan {
        Some(p) => p.range().1 - p.range().0,
        None => splits.iter().map(|s| s.frame_count()).sum(),
    };
    if !a.quiet {
        eprintln!(
            "wrote {} files for {frames} frames from {} to {}",
            written.len() + 1,
            ds.root.display(),
            out_dir.display()
        );
    }
    cli::report_skipped(&problems, &a.out.join("problems.json"));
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

/// Shards can be cut only where an MCAP file starts: say so when that leaves some shards with
/// far fewer frames than others (an empty shard wastes a Slurm task), and what balances them.
fn warn_unbalanced(p: &Plan, max: Option<u64>) {
    let n = p.bounds.len() - 1;
    let sizes: Vec<u64> = p.bounds.windows(2).map(|w| w[1] - w[0]).collect();
    let mean = p.total() as f64 / n as f64;
    let small: Vec<usize> = (0..n).filter(|&i| (sizes[i] as f64) < mean / 2.0).collect();
    if small.is_empty() {
        return;
    }
    let empty = small.iter().filter(|&&i| sizes[i] == 0).count();
    let limit = max.map_or(String::new(), |m| format!(" and every {m} frames"));
    let fix = ((mean / 2.0) as u64).max(1);
    // every shard's size for a readable count of shards; a Slurm array of 1,000 gets the count only
    let sizes = if n <= 32 {
        format!("; frames per shard: {sizes:?}")
    } else {
        String::new()
    };
    eprintln!(
        "warning: {} of {n} shards get less than half their share of {:.0} frames ({empty} \
         none{sizes}): MCAP files start only at recordings{limit}; --mcap-max-frames {fix} \
         (or fewer shards) balances them",
        small.len(),
        mean,
    );
}

/// OUT inside DATASET (or equal to it) would write into the dataset being read: refused.
fn refuse_out_inside(dataset: &std::path::Path, out: &std::path::Path) -> Result<()> {
    // A file (one MCAP) cannot hold OUT; a missing DATASET is the source's error to give.
    let Ok(ds) = dataset.canonicalize() else {
        return Ok(());
    };
    if !ds.is_dir() {
        return Ok(());
    }
    // OUT may not exist yet: its nearest existing ancestor, resolved, plus the rest.
    let mut existing = out.to_path_buf();
    let mut rest = Vec::new();
    while !existing.exists() {
        match (existing.file_name(), existing.parent()) {
            (Some(n), Some(p)) => {
                rest.push(n.to_owned());
                existing = if p.as_os_str().is_empty() {
                    ".".into()
                } else {
                    p.to_path_buf()
                };
            }
            _ => break,
        }
    }
    let mut full = existing.canonicalize().unwrap_or(existing);
    full.extend(rest.iter().rev());
    if full.starts_with(&ds) {
        return Err(Error::new(
            out,
            format!(
                "is inside the dataset being converted ({}): choose an --out outside it",
                ds.display()
            ),
        ));
    }
    Ok(())
}

/// Everything that makes two shards parts of the same run: the source, its frames, and every
/// option that changes a byte of the output (`merge` requires it equal in all shards).
fn fingerprint(a: &Args, source: &str) -> serde_json::Value {
    json!({
        "command": "convert",
        "version": env!("CARGO_PKG_VERSION"),
        "source": source,
        "to": a.to.iter().map(|t| format!("{t:?}").to_lowercase()).collect::<Vec<_>>(),
        "schema": a.schema.name(),
        "block_order": a.block_order,
        "scene_diff": a.scene_diff,
        "lang_folder": a.lang_folder,
        "row_group_rows": a.row_group_rows,
        "rows_per_file": a.rows_per_file,
        "images": format!("{:?}", a.images).to_lowercase(),
        "tactile": a.tactile,
        "mcap_max_frames": mcap_max(a),
        "mcap_compression": format!("{:?}", a.mcap_compression).to_lowercase(),
        "mcap_zstd_level": a.mcap_zstd_level,
    })
}

type RowChunk = (usize, Vec<Frame>, Vec<[f64; WIDTH]>);

/// Frames read per parallel batch in `convert --to parquet`: small, so the writer starts early.
const PIPE_CHUNK: u64 = 512;

/// Every episode's frames and feature rows, in order, a chunk at a time, through three stages
/// that overlap: a reader thread (inflating in parallel on the rayon pool), a thread computing
/// the feature rows, and `f` on this thread (encoding and compressing the output). The reader
/// never waits for rows or the writer unless their queues are full. Scene diffs need a frame's
/// neighbours: the last frame of each chunk is held back until the next one arrives.
fn pipelined_rows(
    s: &Split,
    pieces: &[Piece],
    chunk: u64,
    order: BlockOrder,
    diff: DiffDirection,
    mut f: impl FnMut(&Episode, &[Frame], &[[f64; WIDTH]]) -> Result<()>,
) -> Result<()> {
    let stopped = || Error::msg("the writer stopped");
    std::thread::scope(|scope| {
        // (episode, frames, episode complete)
        // 32 chunks (~7 MB) of slack: the reader runs ahead while the writer flushes a row group.
        let (ftx, frx) = std::sync::mpsc::sync_channel::<Result<(usize, Vec<Frame>, bool)>>(32);
        let (rtx, rrx) = std::sync::mpsc::sync_channel::<Result<RowChunk>>(2);
        scope.spawn(move || {
            for (k, p) in pieces.iter().enumerate() {
                let ep = &s.episodes[p.episode];
                // One frame either side of a piece cut inside its episode: its diffs need them.
                let r = s
                    .for_each_chunk_in(ep, p.first.saturating_sub(1), p.last + 1, chunk, |c| {
                        ftx.send(Ok((k, c.to_vec(), false))).map_err(|_| stopped())
                    })
                    .and_then(|_| ftx.send(Ok((k, Vec::new(), true))).map_err(|_| stopped()));
                if let Err(e) = r {
                    let _ = ftx.send(Err(e));
                    return;
                }
            }
        });
        scope.spawn(move || {
            // `window`: the last emitted frame (if `has_prev`) followed by the pending ones.
            let mut window: Vec<Frame> = Vec::new();
            let mut has_prev = false;
            for m in frx {
                let (k, c, complete) = match m {
                    Ok(x) => x,
                    Err(e) => {
                        let _ = rtx.send(Err(e));
                        return;
                    }
                };
                window.extend(c);
                // Rows of all pending frames but the last (unless the episode is complete),
                // with the previous frame as the context of the first.
                let off = usize::from(has_prev);
                let n = (window.len() - off).saturating_sub(usize::from(!complete));
                if n > 0 {
                    let ep = &s.episodes[pieces[k].episode];
                    let mut rows = features::episode_rows(&window, ep.scene, order, diff);
                    rows.truncate(off + n);
                    rows.drain(..off);
                    let frames = window[off..off + n].to_vec();
                    window.drain(..off + n - 1);
                    has_prev = true;
                    if rtx.send(Ok((k, frames, rows))).is_err() {
                        return;
                    }
                }
                if complete {
                    window.clear();
                    has_prev = false;
                }
            }
        });
        for m in rrx {
            let (k, frames, rows) = m?;
            // Only the piece's own frames: the context frames read beside it belong to others.
            let p = &pieces[k];
            let keep = |fr: &Frame| p.first <= fr.frame && fr.frame <= p.last;
            let lo = frames.iter().position(keep).unwrap_or(frames.len());
            let hi = frames.iter().rposition(keep).map_or(lo, |i| i + 1);
            if lo < hi {
                f(&s.episodes[p.episode], &frames[lo..hi], &rows[lo..hi])?;
            }
        }
        Ok(())
    })
}

/// The split as a LeRobot dataset in OUT/lerobot/<split>.
fn write_lerobot(
    a: &Args,
    s: &Split,
    source: &str,
    out: &Output,
    video: Option<lerobot::video::VideoOptions>,
) -> Result<Vec<Written>> {
    let root = out.dir().join("lerobot").join(&s.name);
    crate::fsx::create_dir_all(&root)?;
    let opts = lerobot::Options {
        layout: a.lerobot_episodes,
        task_text: a.lerobot_task,
        action: a.lerobot_action,
        video,
        lang_folder: a.lang_folder.clone(),
        chunks_size: a.lerobot_chunk_size,
        data_files_size_in_mb: a.lerobot_data_file_mb,
        video_files_size_in_mb: a.lerobot_video_file_mb,
        source: source.to_string(),
    };
    let total: u64 = match a.lerobot_episodes {
        lerobot::episodes::Layout::Recordings => s.frame_count(),
        lerobot::episodes::Layout::Annotations => s.lang_folder(&a.lang_folder).map_or(0, |l| {
            l.annotations
                .iter()
                .map(|x| x.end.saturating_sub(x.start))
                .sum()
        }),
    };
    let pb = progress::bar(total, &format!("{} lerobot", s.name), a.quiet);
    // A warning (frames left out of a layout) shows under --quiet too.
    let w = lerobot::write_split(s, &opts, &root, &|n| pb.inc(n), &|m| {
        pb.suspend(|| eprintln!("warning: {m}"));
    });
    pb.finish_and_clear();
    // Name files where they will be (OUT/...), not in the staging folder that is about to go.
    w.map_err(|mut e| {
        if let Some(rel) = e.path.as_ref().and_then(|p| p.strip_prefix(out.dir()).ok()) {
            e.path = Some(a.out.join(rel));
        }
        e
    })
}

/// One MCAP file per recording of the split (sliced at `--mcap-max-frames`).
fn write_mcap(
    a: &Args,
    s: &Split,
    pieces: &[Piece],
    source: &str,
    out: &Output,
) -> Result<Vec<Written>> {
    let dir = out.dir().join("mcap").join(&s.name);
    crate::fsx::create_dir_all(&dir)?;
    let opts = mcap_sink::Options {
        images: a.images,
        compression: a.mcap_compression,
        zstd_level: a.mcap_zstd_level,
        tactile: a.tactile,
        block_order: a.block_order,
        lang_folder: a.lang_folder.clone(),
        source: source.to_string(),
    };
    let lang = s.lang_folder(&a.lang_folder);
    let stats = match &s.store {
        FrameStore::Npz(d) if s.has_statistics => {
            Some(crate::fsx::read_input(&d.join("statistics.yaml")).at(&d.join("statistics.yaml"))?)
        }
        _ => None,
    };
    let mut slices = Vec::new();
    for p in pieces {
        let ep = &s.episodes[p.episode];
        // A shard's pieces start and end at file boundaries (the plan cuts only there).
        for (first, last) in mcap_sink::slice_ranges(ep, mcap_max(a))
            .into_iter()
            .filter(|&(f, _)| p.first <= f && f <= p.last)
        {
            slices.push(mcap_sink::Slice {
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
    // Files are written one per core at a time: each file's zstd runs serially in its writer
    // thread, and with one writer the inflating cores wait on it (docs/BENCHMARKS.md). Every
    // writer shares the rayon pool for reading and encoding.
    let n_frames: u64 = slices.iter().map(|sl| sl.last - sl.first + 1).sum();
    let pb = progress::bar(n_frames, &format!("{} mcap", s.name), a.quiet);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let failed = std::sync::atomic::AtomicBool::new(false);
    let workers = rayon::current_num_threads().min(slices.len()).max(1);
    let results: Vec<Vec<(usize, Result<Written>)>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..workers)
            .map(|_| {
                scope.spawn(|| {
                    let mut done = Vec::new();
                    use std::sync::atomic::Ordering::SeqCst;
                    while !failed.load(SeqCst) {
                        let i = next.fetch_add(1, SeqCst);
                        let Some(sl) = slices.get(i) else { break };
                        let path = dir.join(format!("episode_{:07}_{:07}.mcap", sl.first, sl.last));
                        let r = crate::error::catch(&path, || {
                            mcap_sink::write_slice(&path, sl, &opts, &|n| pb.inc(n))
                        });
                        if r.is_ok() {
                            out.sync_soon(&path);
                        }
                        failed.fetch_or(r.is_err(), SeqCst);
                        done.push((i, r));
                    }
                    done
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join().unwrap_or_else(|p| {
                    let e = Error::new(
                        &dir,
                        format!("internal error: {}", crate::error::panic_text(&*p)),
                    );
                    vec![(usize::MAX, Err(e))]
                })
            })
            .collect()
    });
    pb.finish_and_clear();
    let mut all: Vec<(usize, Result<Written>)> = results.into_iter().flatten().collect();
    all.sort_by_key(|(i, _)| *i);
    all.into_iter().map(|(_, r)| r).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Chunk boundaries inside an episode must not change a row: the pipelined rows equal the
    /// rows of each whole episode, in both diff directions, whatever the chunk size.
    #[test]
    fn pipelined_rows_match_whole_episodes_across_chunk_boundaries() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/mini_D");
        let ds = Dataset::open(&root).unwrap();
        let s = ds.split("training").unwrap();
        for diff in [DiffDirection::Backward, DiffDirection::Forward] {
            let mut want: Vec<(u64, [f64; WIDTH])> = Vec::new();
            for ep in &s.episodes {
                let frames = s.episode_frames(ep, |_| ()).unwrap();
                let rows = features::episode_rows(&frames, ep.scene, BlockOrder::Colour, diff);
                want.extend(frames.iter().map(|f| f.frame).zip(rows));
            }
            assert!(want.iter().any(|(_, r)| r[53..].iter().any(|&d| d != 0.0)));
            let whole = shard::pieces(None, 0, s);
            // Pieces cut inside episodes (as shards cut them) give the same rows as well.
            let cut: Vec<Piece> = whole
                .iter()
                .flat_map(|p| {
                    let mid = p.first + (p.last - p.first) / 3;
                    [
                        Piece { last: mid, ..*p },
                        Piece {
                            first: mid + 1,
                            ..*p
                        },
                    ]
                })
                .collect();
            let mut got = Vec::new();
            pipelined_rows(s, &cut, 5, BlockOrder::Colour, diff, |_, frames, rows| {
                got.extend(frames.iter().map(|f| f.frame).zip(rows.iter().copied()));
                Ok(())
            })
            .unwrap();
            let bits = |v: &[(u64, [f64; WIDTH])]| -> Vec<(u64, Vec<u64>)> {
                v.iter()
                    .map(|(f, r)| (*f, r.map(f64::to_bits).to_vec()))
                    .collect()
            };
            assert_eq!(bits(&got), bits(&want), "pieces {diff:?}");
            for chunk in [1, 2, 7, 64, crate::source::CHUNK] {
                let mut got = Vec::new();
                pipelined_rows(
                    s,
                    &whole,
                    chunk,
                    BlockOrder::Colour,
                    diff,
                    |_, frames, rows| {
                        got.extend(frames.iter().map(|f| f.frame).zip(rows.iter().copied()));
                        Ok(())
                    },
                )
                .unwrap();
                assert_eq!(got.len(), want.len(), "chunk {chunk}");
                for (g, w) in got.iter().zip(&want) {
                    assert_eq!(g.0, w.0, "chunk {chunk}");
                    assert_eq!(
                        g.1.map(f64::to_bits),
                        w.1.map(f64::to_bits),
                        "frame {} chunk {chunk} {diff:?}",
                        g.0
                    );
                }
            }
        }
    }
}
