//! The meta JSON files: info.json, stats.json, and calvin.json (our provenance).

use serde_json::{json, Value};

use crate::source::Split;
use episodes::Plan;

use super::*;

pub(super) fn mib(mb: f64) -> f64 {
    mb * (1u64 << 20) as f64
}

/// An integral size as LeRobot writes it (100, not 100.0).
pub(super) fn json_number(x: f64) -> Value {
    if x.fract() == 0.0 && x.abs() < 1e15 {
        json!(x as i64)
    } else {
        json!(x)
    }
}

/// meta/stats.json from every feature's summary.
pub(super) fn stats_json(feats: &[Feature], total: &[Summary]) -> Value {
    let mut st = serde_json::Map::new();
    for (f, sum) in feats.iter().zip(total) {
        let image = matches!(f.kind, Kind::Video(_));
        st.insert(f.name.to_string(), stats::to_json(sum, image));
    }
    Value::Object(st)
}

/// meta/info.json: LeRobot's description of the dataset and its features.
pub(super) fn info_json(
    s: &Split,
    o: &Options,
    feats: &[Feature],
    video_info: &[Value],
    episodes: usize,
    frames: u64,
    plan: &Plan,
) -> Value {
    let mut fj = serde_json::Map::new();
    for f in feats {
        let (dtype, shape) = match f.kind {
            Kind::Vector(n) => ("float32", json!([n])),
            Kind::Float => ("float32", json!([1])),
            Kind::Int => ("int64", json!([1])),
            Kind::Video(c) => {
                let k = VIDEOS[c].1;
                // a depth map has one channel (CALVIN stores it as [H, W])
                let ch = if is_depth(c) { 1 } else { k.shape[2] };
                ("video", json!([k.shape[0], k.shape[1], ch]))
            }
        };
        let mut d = json!({"dtype": dtype, "shape": shape, "names": f.names});
        if let Kind::Video(c) = f.kind {
            d["info"] = video_info[c].clone();
        }
        fj.insert(f.name.to_string(), d);
    }
    let split_key = if s.name == "training" {
        "train"
    } else {
        s.name.as_str()
    };
    if o.version == Version::V21 {
        let cams = if o.video.is_some() {
            cameras(o.depth).len()
        } else {
            0
        };
        return json!({
            "codebase_version": Version::V21.codebase(),
            "robot_type": ROBOT_TYPE,
            "total_episodes": episodes,
            "total_frames": frames,
            "total_tasks": plan.tasks.len(),
            "total_videos": episodes * cams,
            "total_chunks": (episodes as u64).div_ceil(o.chunks_size),
            "chunks_size": o.chunks_size,
            "fps": FPS,
            "splits": {split_key: format!("0:{episodes}")},
            "data_path": V21_DATA,
            "video_path": o.video.as_ref().map(|_| V21_VIDEO),
            "features": fj,
        });
    }
    json!({
        "codebase_version": CODEBASE_VERSION,
        "robot_type": ROBOT_TYPE,
        "total_episodes": episodes,
        "total_frames": frames,
        "total_tasks": plan.tasks.len(),
        "chunks_size": o.chunks_size,
        "data_files_size_in_mb": json_number(o.data_files_size_in_mb),
        "video_files_size_in_mb": json_number(o.video_files_size_in_mb),
        "fps": FPS,
        "splits": {split_key: format!("0:{episodes}")},
        "data_path": format!("data/{CHUNK_FILE}.parquet"),
        "video_path": o.video.as_ref().map(|_| format!("videos/{{video_key}}/{CHUNK_FILE}.mp4")),
        "features": fj,
    })
}

/// meta/calvin.json: what LeRobot has no place for, where the dataset came from and how it
/// was cut.
pub(super) fn calvin_json(s: &Split, o: &Options, plan: &Plan) -> Value {
    json!({
        "tool": "calvin-tool",
        "version": env!("CARGO_PKG_VERSION"),
        "source": o.source,
        "split": s.name,
        "episodes": o.layout,
        "task_text": o.task_text,
        "action": o.action,
        "lang_folder": o.lang_folder,
        "video": o.video,
        "depth": o.depth,
        "lerobot_version": o.version,
        "block_order": "colour",
        "play_task": episodes::PLAY_TASK,
        "unannotated_recordings": plan.unannotated,
        "conventions": crate::model::conventions(),
    })
}
