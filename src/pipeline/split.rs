//! `split`: few-shot training sets drawn from the labeled windows with the documented
//! SplitMix64 shuffle (`crate::derive::split`), and the evaluation set (docs/windows.md).

use std::path::PathBuf;
use std::sync::Arc;

use arrow::array::{ArrayRef, Int32Array, Int64Array, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Field, Schema};
use serde_json::json;

use crate::derive::split::permutation;
use crate::derive::windows::labeled_order;
use crate::error::{Error, Result};
use crate::model::{Annotation, TASKS};
use crate::sink::output::{Output, Spec};
use crate::sink::parquet::write_table;
use crate::sink::write_json;
use crate::source::{Dataset, ReadOptions, Split};

/// One split run: the flags of `calvin-tool split` (cli/split.rs documents each).
pub struct Request {
    pub dataset: PathBuf,
    pub out: PathBuf,
    pub n: Vec<usize>,
    pub seed: Vec<u64>,
    pub allow_short: bool,
    pub lang_folder: String,
    pub force: bool,
    pub quiet: bool,
    /// How DATASET is read (the reading flags every command shares).
    pub read: ReadOptions,
}

/// split's outputs in OUT; splits/manifest.json lists them and is moved into place last.
const SPEC: Spec = Spec {
    manifest: "splits/manifest.json",
    owns: &["splits"],
};

fn windows<'a>(s: &'a Split, folder: &str) -> Vec<(usize, &'a Annotation)> {
    let anns = s
        .lang_folder(folder)
        .map(|l| l.annotations.as_slice())
        .unwrap_or(&[]);
    labeled_order(s, anns)
        .into_iter()
        .enumerate()
        .map(|(id, (_, a))| (id, a))
        .collect()
}

/// The first three of a list and how many more: error lines stay one line.
fn first_few(v: &[String]) -> String {
    let head = v.iter().take(3).cloned().collect::<Vec<_>>().join(", ");
    match v.len() {
        0..=3 => head,
        n => format!("{head} and {} more", n - 3),
    }
}

fn record(id: usize, a: &Annotation, rank: Option<usize>) -> serde_json::Value {
    json!({"window_id": id, "annotation": a.index, "task": a.task, "task_id": a.task_id, "episode": a.episode,
           "indx_start": a.start, "indx_end": a.end, "rank": rank})
}

/// Draw the splits of `a.dataset`'s labeled windows into `a.out`.
pub fn run(a: &Request) -> Result<()> {
    super::refuse_out_inside(&a.dataset, &a.out, true)?;
    let ds = Dataset::open(&a.dataset, &a.read)?;
    let train = ds
        .split("training")
        .ok_or_else(|| Error::new(&ds.root, "no training split"))?;
    let wins = windows(train, &a.lang_folder);
    if wins.is_empty() {
        return Err(Error::new(
            &train.dir,
            format!(
                "no labeled windows: {} has no annotations inside the training episodes",
                a.lang_folder
            ),
        ));
    }
    // Window ids are rows of `windows`' labeled.npy: say whether OUT holds that file.
    let feats = a.out.join("windows").join("features.json");
    let windows_note = match crate::fsx::read_input_text(&feats)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
    {
        Some(doc) => {
            let n = doc["counts"]["training"]["labeled"].as_u64();
            if n != Some(wins.len() as u64) {
                return Err(Error::new(
                    &feats,
                    format!("holds {n:?} labeled training windows, this split draws from {}: run windows and split on the same DATASET and --lang-folder", wins.len()),
                ));
            }
            format!("window ids are rows of {}", a.out.join("windows/training/labeled.npy").display())
        }
        None => format!(
            "window ids are rows of the labeled.npy that `calvin-tool windows {} --out {}` writes (not there yet)",
            a.dataset.display(),
            a.out.display()
        ),
    };
    let out = Output::begin(&a.out, SPEC, a.force)?;
    let dir = out.dir().join("splits");
    crate::fsx::create_dir_all(&dir)?;
    let by_task: Vec<Vec<usize>> = (0..TASKS.len())
        .map(|t| {
            wins.iter()
                .filter(|(_, w)| w.task_id == Some(t))
                .map(|(id, _)| *id)
                .collect()
        })
        .collect();
    let mut short = Vec::new();
    for &n in &a.n {
        let s: Vec<String> = by_task
            .iter()
            .enumerate()
            .filter(|(_, v)| v.len() < n)
            .map(|(t, v)| format!("{} ({})", TASKS[t], v.len()))
            .collect();
        if !s.is_empty() {
            short.push((n, s));
        }
    }
    if !short.is_empty() && !a.allow_short {
        let msg: Vec<String> = short
            .iter()
            .map(|(n, s)| format!("N={n}: {} of 34 tasks short ({})", s.len(), first_few(s)))
            .collect();
        // The value that fits the data: the largest N every task has (often 0 on a small
        // dataset, which lacks most of CALVIN's 34 tasks).
        let fewest = by_task.iter().map(|v| v.len()).min().unwrap_or(0);
        let fits = if fewest == 0 {
            format!(
                "{} of 34 tasks have no window here, so every N needs --allow-short",
                by_task.iter().filter(|v| v.is_empty()).count()
            )
        } else {
            format!("every task has at least {fewest} windows here: --n up to {fewest} needs no --allow-short")
        };
        return Err(Error::new(
            &ds.root,
            format!(
                "tasks with fewer windows than N (use --allow-short to keep what they have): {}; {fits}",
                msg.join("; ")
            ),
        ));
    }
    for &seed in &a.seed {
        let perms: Vec<Vec<usize>> = by_task
            .iter()
            .enumerate()
            .map(|(t, ids)| permutation(ids, seed, t as u64))
            .collect();
        for &n in &a.n {
            let mut recs = Vec::new();
            let mut ids = Vec::new();
            for p in &perms {
                for (rank, &id) in p.iter().take(n).enumerate() {
                    ids.push(id);
                    recs.push((id, rank));
                }
            }
            let stem = format!("fewshot_n{n}_seed{seed}");
            let shorts = short
                .iter()
                .find(|(m, _)| *m == n)
                .map(|(_, s)| s.clone())
                .unwrap_or_default();
            write_json(
                &dir.join(format!("{stem}.json")),
                &json!({
                    "n": n, "seed": seed, "split": "training", "lang_folder": a.lang_folder,
                    "rng": "SplitMix64 per task, state = seed * 0x9E3779B97F4A7C15 + task_id + 1; Fisher-Yates over window ids; first N (docs/windows.md)",
                    "window_ids": ids,
                    "windows": recs.iter().map(|&(id, r)| record(id, wins[id].1, Some(r))).collect::<Vec<_>>(),
                    "short_tasks": shorts,
                }),
            )?;
            let schema = Arc::new(Schema::new(vec![
                Field::new("window_id", DataType::Int64, false),
                Field::new("annotation", DataType::Int64, false),
                Field::new("task", DataType::Utf8, false),
                Field::new("task_id", DataType::Int32, false),
                Field::new("episode", DataType::Int64, true),
                Field::new("rank", DataType::Int64, false),
            ]));
            let cols: Vec<ArrayRef> = vec![
                Arc::new(Int64Array::from(
                    recs.iter().map(|r| r.0 as i64).collect::<Vec<_>>(),
                )),
                Arc::new(Int64Array::from(
                    recs.iter()
                        .map(|r| wins[r.0].1.index as i64)
                        .collect::<Vec<_>>(),
                )),
                Arc::new(StringArray::from(
                    recs.iter()
                        .map(|r| wins[r.0].1.task.as_str())
                        .collect::<Vec<_>>(),
                )),
                Arc::new(Int32Array::from(
                    recs.iter()
                        .map(|r| wins[r.0].1.task_id.unwrap_or(0) as i32)
                        .collect::<Vec<_>>(),
                )),
                Arc::new(Int64Array::from(
                    recs.iter()
                        .map(|r| wins[r.0].1.episode.map(|e| e as i64))
                        .collect::<Vec<_>>(),
                )),
                Arc::new(Int64Array::from(
                    recs.iter().map(|r| r.1 as i64).collect::<Vec<_>>(),
                )),
            ];
            write_table(
                &dir.join(format!("{stem}.parquet")),
                RecordBatch::try_new(schema, cols).map_err(|e| Error::msg(e.to_string()))?,
            )?;
            if !a.quiet {
                crate::note!(
                    "{stem}: {} windows over {} tasks{}",
                    ids.len(),
                    perms.iter().filter(|p| !p.is_empty()).count(),
                    if shorts.is_empty() {
                        String::new()
                    } else {
                        format!(
                            "; {} tasks short ({}; all in {stem}.json)",
                            shorts.len(),
                            first_few(&shorts)
                        )
                    }
                );
            }
        }
    }
    let val = ds
        .split("validation")
        .map(|v| windows(v, &a.lang_folder))
        .unwrap_or_default();
    write_json(
        &dir.join("eval.json"),
        &json!({
            "split": "validation", "lang_folder": a.lang_folder,
            "window_ids": val.iter().map(|(id, _)| id).collect::<Vec<_>>(),
            "windows": val.iter().map(|(id, w)| record(*id, w, None)).collect::<Vec<_>>(),
        }),
    )?;
    let mut files = crate::sink::output::files_below(out.dir(), &dir)?;
    files.push(SPEC.manifest.to_string());
    write_json(
        &out.dir().join(SPEC.manifest),
        &json!({
            "tool": "calvin-tool", "version": env!("CARGO_PKG_VERSION"),
            "source": ds.source_path().display().to_string(), "n": a.n, "seed": a.seed,
            "allow_short": a.allow_short, "lang_folder": a.lang_folder, "labeled_windows": wins.len(),
            "windows": windows_note, "files": files,
        }),
    )?;
    out.commit()?;
    if !a.quiet {
        crate::note!("{windows_note}");
    }
    Ok(())
}
