//! `info --json`'s document (docs/info-json.md): what a dataset holds, from its side files, the
//! folder listing and the npy headers of one frame. `report` shows the same numbers.

use serde_json::{json, Value};

use crate::error::Result;
use crate::model::TASKS;
use crate::source::calvin::npz::frame_file;
use crate::source::calvin::Tree;
use crate::source::{Dataset, FrameStore, ReadOptions, Split};

/// The document of the dataset at `path`, opened leniently (its problems are in the document).
pub fn open(path: &std::path::Path, opts: &ReadOptions) -> Result<Value> {
    document(&Dataset::open_lenient(path, opts)?)
}

fn npz_keys(split: &Split) -> Result<Value> {
    // A pipe's frames keep only their state vectors: no npy headers to show.
    if !matches!(split.store, FrameStore::Npz(_)) || matches!(split.tree, Tree::Stream(_)) {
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
    let mut npz = split.tree.npz(&split.dir, frame)?;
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
            "incomplete": s.incomplete.iter().map(|p| p.to_string()).collect::<Vec<_>>(),
        }));
    }
    let mut doc = json!({
        "format": "calvin-tool info 1",
        "calvin_tool_version": env!("CARGO_PKG_VERSION"),
        "root": ds.root.display().to_string(),
        "splits": splits,
    });
    if let Some(a) = archive(ds) {
        doc["archive"] = a;
    }
    Ok(doc)
}

/// The archive a dataset was read from (absent for a folder): what `info` on a zip shows.
fn archive(ds: &Dataset) -> Option<Value> {
    let tree = &ds.splits.first()?.tree;
    let trunc = tree
        .truncation()
        .map(|t| json!({"complete_bytes": t.at, "bytes": t.len, "detail": t.detail}));
    match tree {
        Tree::Disk => None,
        Tree::Zip(z) => Some(json!({
            "path": z.path.display().to_string(),
            "kind": "zip",
            "bytes": z.len,
            "members": z.members.len(),
            "central_directory": z.truncated.is_none(),
            "index_bytes": z.index.heap_bytes() + 32 * z.members.len() as u64,
            "truncated": trunc,
        })),
        Tree::Stream(st) => {
            let (held, spilled) = st.held();
            Some(json!({
                "path": "-",
                "kind": "zip from a pipe",
                "bytes": st.bytes,
                "sha256": st.sha256,
                "members": st.members,
                "state_rows": held,
                "state_rows_spilled": spilled,
                "truncated": trunc,
            }))
        }
    }
}
