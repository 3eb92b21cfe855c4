//! `info`'s document ([`crate::source::describe`]) as the text `calvin-tool info` prints: the
//! splits' table, each split's episodes, gaps, stray files, language folders and npz keys, and
//! the annotations per task. `info --json` prints the document itself.

use serde_json::Value;

use crate::model::TASKS;
use crate::source::calvin::npy::shape_str;

/// The text of `doc` (as [`crate::source::describe::document`] builds it).
pub fn info(doc: &Value) -> String {
    use std::fmt::Write;
    let mut o = String::new();
    let splits = doc["splits"].as_array().unwrap();
    let _ = writeln!(o, "CALVIN dataset {}", doc["root"].as_str().unwrap());
    if let Some(a) = doc.get("archive") {
        let _ = writeln!(
            o,
            "read from {} ({}, {} bytes, {} members)",
            a["path"].as_str().unwrap_or(""),
            a["kind"].as_str().unwrap_or(""),
            a["bytes"],
            a["members"]
        );
        if let Some(d) = a["truncated"]["detail"].as_str() {
            let _ = writeln!(
                o,
                "TRUNCATED: {d} (commands that read frames need --skip-bad)"
            );
        }
    }
    let _ = writeln!(o);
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
        for p in s["incomplete"].as_array().into_iter().flatten() {
            let _ = writeln!(o, "  INCOMPLETE: {}", p.as_str().unwrap_or(""));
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
