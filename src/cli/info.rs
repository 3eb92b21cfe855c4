//! `calvin-tool info DATASET [--json]`
//!
//! What a CALVIN dataset holds: splits, episodes (ranges, lengths, scenes), annotations per task
//! in CALVIN's task order, the embedding width of each language folder, the npz keys of one frame
//! (dtype and shape), stray frames, gaps and problems. Reads the side files, the folder listing
//! and the npy headers of a single frame, so it answers in seconds on any split.
//! `--json` prints the document described in docs/info-json.md.

use std::path::PathBuf;
use std::process::ExitCode;

use serde_json::{json, Value};

use crate::error::Result;
use crate::model::TASKS;
use crate::source::calvin::npy::shape_str;
use crate::source::calvin::npz::{frame_file, Npz};
use crate::source::{Dataset, FrameStore, Split};

/// Inspect a CALVIN dataset (side files and one frame).
#[derive(clap::Args)]
pub struct Args {
    #[arg(help = crate::cli::DATASET_HELP)]
    pub dataset: PathBuf,
    /// Print a machine-readable JSON document (see docs/info-json.md)
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> Result<ExitCode> {
    let ds = Dataset::open_lenient(&a.dataset)?;
    let doc = document(&ds)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&doc).expect("json"));
    } else {
        print!("{}", human(&doc));
    }
    Ok(ExitCode::SUCCESS)
}

fn npz_keys(split: &Split) -> Result<Value> {
    if !matches!(split.store, FrameStore::Npz(_)) {
        return Ok(json!(null));
    }
    let Some(ep) = split
        .episodes
        .iter()
        .find(|e| split.missing_frames(e) < e.len())
    else {
        return Ok(json!(null));
    };
    let frame = *split
        .frame_files
        .iter()
        .find(|&&f| ep.contains(f))
        .expect("episode has a frame");
    let path = frame_file(&split.dir, frame);
    let mut npz = Npz::open(&path)?;
    let mut keys = Vec::new();
    for k in npz.keys() {
        let h = npz.member_header(&k)?;
        keys.push(json!({"key": k, "dtype": h.descr, "shape": h.shape}));
    }
    Ok(json!({"file": path.file_name().unwrap().to_string_lossy(), "keys": keys}))
}

pub fn document(ds: &Dataset) -> Result<Value> {
    let mut splits = Vec::new();
    for s in &ds.splits {
        let episodes: Vec<Value> = s
            .episodes
            .iter()
            .map(|e| json!({"index": e.index, "first_frame": e.start, "last_frame": e.end, "length": e.len(), "scene": e.scene.letter(), "missing_frames": s.missing_frames(e)}))
            .collect();
        let lang: Vec<Value> = s
            .lang
            .iter()
            .map(|l| {
                let mut tasks: Vec<Value> = TASKS
                    .iter()
                    .enumerate()
                    .map(|(id, t)| json!({"task_id": id, "task": t, "annotations": l.annotations.iter().filter(|a| a.task_id == Some(id)).count()}))
                    .collect();
                let mut unknown: Vec<&str> = l.annotations.iter().filter(|a| a.task_id.is_none()).map(|a| a.task.as_str()).collect();
                unknown.sort_unstable();
                unknown.dedup();
                for u in unknown {
                    tasks.push(json!({"task_id": null, "task": u, "annotations": l.annotations.iter().filter(|a| a.task == u).count()}));
                }
                json!({
                    "name": l.name,
                    "annotations": l.annotations.len(),
                    "embedding_dim": l.emb_dim,
                    "tasks": tasks,
                    "task_embeddings": l.task_embeddings.as_ref().map(|(dim, rows)| {
                        let mut t: Vec<&str> = rows.iter().map(|r| r.task.as_str()).collect();
                        t.dedup();
                        json!({"embedding_dim": dim, "tasks": t.len(), "rows": rows.len()})
                    }),
                })
            })
            .collect();
        let scene_info = s.scene_info.as_ref().map(|si| {
            si.iter()
                .map(|(sc, a, b)| json!({"scene": sc.letter(), "first_frame": a, "last_frame": b}))
                .collect::<Vec<_>>()
        });
        splits.push(json!({
            "name": s.name,
            "path": s.dir.display().to_string(),
            "episodes": s.episodes.len(),
            "frames": s.frame_count(),
            // null for our Parquet/MCAP: no npz files behind them (not "0 files").
            "npz_files": matches!(s.store, FrameStore::Npz(_)).then_some(s.frame_files.len()),
            "episode_rows": s.rows,
            "episode_list": episodes,
            "ep_lens": s.ep_lens,
            "scene_info": scene_info,
            "statistics_yaml": s.has_statistics,
            "lang_folders": lang,
            "npz": npz_keys(s)?,
            "stray_frames": s.stray_frames(),
            "gaps": s.gaps(),
            "problems": s.problems.iter().map(|p| p.to_string()).collect::<Vec<_>>(),
            "notes": s.notes,
        }));
    }
    Ok(json!({
        "format": "calvin-tool info 1",
        "calvin_tool_version": env!("CARGO_PKG_VERSION"),
        "root": ds.root.display().to_string(),
        "splits": splits,
    }))
}

fn human(doc: &Value) -> String {
    use std::fmt::Write;
    let mut o = String::new();
    let splits = doc["splits"].as_array().unwrap();
    let _ = writeln!(o, "CALVIN dataset {}\n", doc["root"].as_str().unwrap());
    let _ = writeln!(
        o,
        "{:<11} {:>8} {:>9} {:>9} {:>6} {:>5} {:>11}",
        "split", "episodes", "frames", "npz files", "stray", "gaps", "annotations"
    );
    for s in splits {
        let ann = s["lang_folders"]
            .get(0)
            .map_or(0, |l| l["annotations"].as_u64().unwrap());
        let _ = writeln!(
            o,
            "{:<11} {:>8} {:>9} {:>9} {:>6} {:>5} {:>11}",
            s["name"].as_str().unwrap(),
            s["episodes"].to_string(),
            s["frames"].to_string(),
            s["npz_files"]
                .as_u64()
                .map_or("-".into(), |n| n.to_string()),
            s["stray_frames"].as_array().unwrap().len(),
            s["gaps"].as_array().unwrap().len(),
            ann
        );
    }
    for s in splits {
        let _ = writeln!(
            o,
            "\n{} episodes (inclusive frame ids, sorted by start):",
            s["name"].as_str().unwrap()
        );
        let _ = writeln!(
            o,
            "  {:>5} {:>10} {:>10} {:>8} {:>5}",
            "index", "first", "last", "length", "scene"
        );
        for e in s["episode_list"].as_array().unwrap() {
            let _ = writeln!(
                o,
                "  {:>5} {:>10} {:>10} {:>8} {:>5}",
                e["index"].to_string(),
                e["first_frame"].to_string(),
                e["last_frame"].to_string(),
                e["length"].to_string(),
                e["scene"].as_str().unwrap()
            );
        }
        if let Some(g) = s["gaps"].as_array().filter(|g| !g.is_empty()) {
            let list: Vec<String> = g.iter().map(|p| format!("{}-{}", p[0], p[1])).collect();
            let _ = writeln!(
                o,
                "  gaps (frame ids not in this folder): {}",
                list.join(", ")
            );
        }
        if let Some(st) = s["stray_frames"].as_array().filter(|g| !g.is_empty()) {
            let list: Vec<String> = st
                .iter()
                .map(|f| format!("episode_{:07}.npz", f.as_u64().unwrap()))
                .collect();
            let _ = writeln!(
                o,
                "  stray files (outside every episode, ignored): {}",
                list.join(", ")
            );
        }
        for l in s["lang_folders"].as_array().unwrap() {
            let dim = l["embedding_dim"]
                .as_u64()
                .map_or("none".into(), |d| d.to_string());
            let _ = writeln!(
                o,
                "  {}: {} annotations, embedding width {dim}",
                l["name"].as_str().unwrap(),
                l["annotations"]
            );
            if let Some(te) = l["task_embeddings"].as_object() {
                let _ = writeln!(
                    o,
                    "    embeddings.npy: {} tasks, {} rows, width {}",
                    te["tasks"], te["rows"], te["embedding_dim"]
                );
            }
        }
        if let Some(npz) = s["npz"].as_object() {
            let _ = writeln!(o, "  npz keys ({}):", npz["file"].as_str().unwrap());
            for k in npz["keys"].as_array().unwrap() {
                let shape: Vec<u64> = k["shape"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|d| d.as_u64().unwrap())
                    .collect();
                let _ = writeln!(
                    o,
                    "    {:<14} {:<4} {}",
                    k["key"].as_str().unwrap(),
                    k["dtype"].as_str().unwrap(),
                    shape_str(&shape)
                );
            }
        }
        for n in s["notes"].as_array().unwrap() {
            let _ = writeln!(o, "  note: {}", n.as_str().unwrap());
        }
        for p in s["problems"].as_array().unwrap() {
            let _ = writeln!(o, "  PROBLEM: {}", p.as_str().unwrap());
        }
    }
    // Annotations per task, one column per split, for the default language folder.
    let _ = writeln!(
        o,
        "\nannotations per task (lang_annotations), CALVIN task order:"
    );
    let _ = write!(o, "  {:>3} {:<26}", "id", "task");
    for s in splits {
        let _ = write!(o, " {:>11}", s["name"].as_str().unwrap());
    }
    o.push('\n');
    for (id, t) in TASKS.iter().enumerate() {
        let _ = write!(o, "  {id:>3} {t:<26}");
        for s in splits {
            let n = s["lang_folders"]
                .as_array()
                .unwrap()
                .iter()
                .find(|l| l["name"] == "lang_annotations")
                .map_or(0, |l| l["tasks"][id]["annotations"].as_u64().unwrap());
            let _ = write!(o, " {n:>11}");
        }
        o.push('\n');
    }
    o
}
