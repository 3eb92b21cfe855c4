//! `windows`: labeled and unlabeled windows as float32 `.npy` tensors with their index, and
//! every frame of each split for readers that cut their own (docs/windows.md). One episode's
//! rows in memory at a time, read through the pipeline's reading half ([`super::stream`]); the
//! tensors are written a window at a time inside the output transaction.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{ArrayRef, BooleanArray, Int32Array, Int64Array, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Field, Schema};
use serde_json::json;

use super::shard::{self, Cuts, Plan};
use super::stream;
use super::WINDOWS as SPEC;
use crate::derive::features::{self, WIDTH};
use crate::derive::windows::{self, Window, FRAMES_INDEX_COLUMNS, INDEX_COLUMNS};
use crate::error::{Error, Result};
use crate::model::BlockOrder;
use crate::schema::DiffDirection;
use crate::sink::npy::NpyWriter;
use crate::sink::output::Output;
use crate::sink::parquet::write_table;
use crate::source::calvin::npz;
use crate::source::ReadOptions;

/// One windows run: the flags of `calvin-tool windows` (cli/windows.rs documents each).
pub struct Request {
    pub dataset: PathBuf,
    pub out: PathBuf,
    pub features: Vec<String>,
    pub labeled_len: u64,
    pub unlabeled_len: u64,
    pub stride: u64,
    pub keep_tail: bool,
    pub splits: Vec<String>,
    pub scene_diff: DiffDirection,
    pub normalize: Option<PathBuf>,
    pub block_order: BlockOrder,
    pub lang_folder: String,
    pub force: bool,
    pub allow_empty: bool,
    pub skip_bad: bool,
    pub num_shards: Option<usize>,
    pub shard_index: Option<usize>,
    /// How DATASET is read (the reading flags every command shares).
    pub read: ReadOptions,
    pub quiet: bool,
}

struct Selection {
    cols: Vec<usize>,
    mean: Vec<f64>,
    scale: Vec<f64>,
}

impl Selection {
    fn row(&self, r: &[f64; WIDTH], out: &mut Vec<f32>) {
        for (k, &c) in self.cols.iter().enumerate() {
            out.push(((r[c] - self.mean[k]) / self.scale[k]) as f32);
        }
    }
}

fn index_schema() -> Arc<Schema> {
    Arc::new(Schema::new(vec![
        Field::new("window", DataType::Int64, false),
        Field::new("split", DataType::Utf8, false),
        Field::new("episode", DataType::Int64, false),
        Field::new("scene", DataType::Utf8, false),
        Field::new("first_frame", DataType::Int64, false),
        Field::new("last_frame", DataType::Int64, false),
        Field::new("padded", DataType::Boolean, false),
        Field::new("pad_frames", DataType::Int64, false),
        Field::new("task", DataType::Utf8, true),
        Field::new("task_id", DataType::Int32, true),
        Field::new("instruction", DataType::Utf8, true),
        Field::new("annotation", DataType::Int64, true),
    ]))
}

#[derive(Default)]
struct Index {
    episode: Vec<i64>,
    scene: Vec<&'static str>,
    first: Vec<i64>,
    last: Vec<i64>,
    pad: Vec<i64>,
    task: Vec<Option<String>>,
    task_id: Vec<Option<i32>>,
    instruction: Vec<Option<String>>,
    annotation: Vec<Option<i64>>,
}

impl Index {
    fn batch(self, split: &str) -> Result<RecordBatch> {
        let n = self.episode.len();
        let cols: Vec<ArrayRef> = vec![
            Arc::new(Int64Array::from((0..n as i64).collect::<Vec<_>>())),
            Arc::new(StringArray::from(vec![split; n])),
            Arc::new(Int64Array::from(self.episode)),
            Arc::new(StringArray::from(self.scene)),
            Arc::new(Int64Array::from(self.first)),
            Arc::new(Int64Array::from(self.last)),
            Arc::new(BooleanArray::from(
                self.pad.iter().map(|&p| p > 0).collect::<Vec<_>>(),
            )),
            Arc::new(Int64Array::from(self.pad)),
            Arc::new(StringArray::from(self.task)),
            Arc::new(Int32Array::from(self.task_id)),
            Arc::new(StringArray::from(self.instruction)),
            Arc::new(Int64Array::from(self.annotation)),
        ];
        RecordBatch::try_new(index_schema(), cols).map_err(|e| Error::msg(e.to_string()))
    }

    /// The same rows as int64 `[N, INDEX_COLUMNS]` (numpy reads it without pyarrow).
    fn npy(&self, path: &Path) -> Result<crate::sink::Written> {
        let n = self.episode.len();
        let mut w = NpyWriter::create(path, "<i8", &[n as u64, INDEX_COLUMNS.len() as u64])?;
        for i in 0..n {
            let scene = ["A", "B", "C", "D"]
                .iter()
                .position(|l| *l == self.scene[i])
                .map_or(-1, |p| p as i64);
            w.push_i64s(&[
                i as i64,
                self.episode[i],
                scene,
                self.first[i],
                self.last[i],
                self.pad[i],
                self.task_id[i].map_or(-1, i64::from),
                self.annotation[i].unwrap_or(-1),
            ])?;
        }
        w.finish()
    }
}

fn load_norm(path: &Path, names: &[String]) -> Result<(Vec<f64>, Vec<f64>)> {
    let text = crate::fsx::read_input_text(path).map_err(|e| Error::new(path, e.to_string()))?;
    let doc: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| Error::new(path, e.to_string()))?;
    let mut mean = Vec::new();
    let mut scale = Vec::new();
    for n in names {
        let c = &doc["columns"][n];
        let (m, s) = (c["mean"].as_f64(), c["std"].as_f64());
        match (m, s) {
            (Some(m), Some(s)) => {
                mean.push(m);
                scale.push(if s == 0.0 { 1.0 } else { s });
            }
            _ => return Err(Error::new(path, format!("no mean/std for feature {n:?} (run `calvin-tool stats` with the same --scene-diff)"))),
        }
    }
    Ok((mean, scale))
}

/// Cut the windows of `a.dataset` into `a.out`.
pub fn run(a: &Request) -> Result<()> {
    let super::Source {
        shard,
        ds,
        problems,
    } = super::Source::open(
        super::SourceArgs {
            dataset: &a.dataset,
            out: &a.out,
            quiet: a.quiet,
            skip_bad: a.skip_bad,
            num_shards: a.num_shards,
            shard_index: a.shard_index,
            read: &a.read,
        },
        &npz::STATE,
        true,
    )?;
    let splits = ds.select(&a.splits)?;
    if a.labeled_len == 0 || a.unlabeled_len == 0 || a.stride == 0 {
        return Err(Error::msg(
            "--labeled-len, --unlabeled-len and --stride must be positive",
        ));
    }
    let all = features::all_fields(a.block_order, a.scene_diff);
    let mut cols = Vec::new();
    let mut groups = Vec::new();
    for g in &a.features {
        for c in features::group(g)? {
            cols.push(c);
            groups.push(g.clone());
        }
    }
    let names: Vec<String> = cols.iter().map(|&c| all[c].name.clone()).collect();
    let (mean, scale) = match &a.normalize {
        Some(p) => load_norm(p, &names)?,
        None => (vec![0.0; cols.len()], vec![1.0; cols.len()]),
    };
    let sel = Selection { cols, mean, scale };
    super::warn_notes(&splits);
    // An empty tensor is almost always a wrong flag: say which, unless asked for.
    if !a.allow_empty {
        // The value that fits every split read: the shortest of their longest recordings.
        let fits = splits
            .iter()
            .map(|s| s.episodes.iter().map(|e| e.len()).max().unwrap_or(0))
            .min()
            .unwrap_or(0);
        for s in &splits {
            let anns = s
                .lang_folder(&a.lang_folder)
                .map_or(&[][..], |l| &l.annotations[..]);
            let n_unl: usize = s
                .episodes
                .iter()
                .map(|e| {
                    let (st, tail) =
                        windows::unlabeled_starts(e, a.unlabeled_len, a.stride, a.keep_tail);
                    st.len() + tail.is_some() as usize
                })
                .sum();
            if n_unl == 0 {
                let longest = s.episodes.iter().map(|e| e.len()).max().unwrap_or(0);
                return Err(Error::new(
                    &s.dir,
                    format!("no {} episode is as long as --unlabeled-len {} (the longest has {longest} frames): pass --unlabeled-len {fits} (the longest window the recordings of every split read allow) or less, --keep-tail, or --allow-empty to write an empty tensor", s.name, a.unlabeled_len),
                ));
            }
            if windows::labeled_order(s, anns).is_empty() {
                return Err(Error::new(
                    &s.dir,
                    format!("no labeled windows in {}: no annotation of {} lies inside an episode (choose --lang-folder, --splits, or --allow-empty)", s.name, a.lang_folder),
                ));
            }
        }
    }
    let plan = shard.map(|sh| Plan::new(&splits, sh, &Cuts::Anywhere));
    let run = fingerprint(a, &ds.root, &sel);
    let Some((out_dir, shard_doc)) =
        shard::target(&a.out, plan.as_ref(), &splits, run, SPEC.manifest, a.force)
    else {
        return Ok(());
    };
    let out = Output::begin(&out_dir, SPEC, a.force)?;
    let root = out.dir().join("windows");
    let f = sel.cols.len() as u64;
    let mut written = Vec::new();
    let mut counts = serde_json::Map::new();
    for (k, s) in splits.iter().enumerate() {
        let dir = root.join(&s.name);
        // A shard writes the labeled windows whose last frame it holds, and the unlabeled
        // windows whose first frame it holds: every window once.
        let owns = |ep: &crate::model::Episode, frame: u64| {
            plan.as_ref().is_none_or(|p| p.owns(k, ep, frame))
        };
        crate::fsx::create_dir_all(&dir)?;
        let anns = s
            .lang_folder(&a.lang_folder)
            .map(|l| l.annotations.as_slice())
            .unwrap_or(&[]);
        let mut order = windows::labeled_order(s, anns);
        order.retain(|(e, ann)| owns(e, ann.end - 1));
        let plans: Vec<Vec<u64>> = s
            .episodes
            .iter()
            .map(|e| {
                let (st, tail) =
                    windows::unlabeled_starts(e, a.unlabeled_len, a.stride, a.keep_tail);
                st.into_iter().chain(tail).filter(|&f| owns(e, f)).collect()
            })
            .collect();
        let n_unl: u64 = plans.iter().map(|st| st.len() as u64).sum();
        // Every frame of the split's episodes once (a shard: the frames it owns), for
        // `calvin_tool.data.Frames`, which draws windows of any length from them.
        let mut owned: Vec<Option<(u64, u64)>> = vec![None; s.episodes.len()];
        for p in shard::pieces(plan.as_ref(), k, s) {
            owned[p.episode] = Some((p.first, p.last));
        }
        let n_frames: u64 = owned.iter().flatten().map(|(a, b)| b - a + 1).sum();
        let mut frames_out = NpyWriter::create(&dir.join("frames.npy"), "<f4", &[n_frames, f])?;
        let mut frames_ix = NpyWriter::create(
            &dir.join("frames_index.npy"),
            "<i8",
            &[n_frames, FRAMES_INDEX_COLUMNS.len() as u64],
        )?;
        let mut lab = NpyWriter::create(
            &dir.join("labeled.npy"),
            "<f4",
            &[order.len() as u64, a.labeled_len, f],
        )?;
        let mut labels = NpyWriter::create(
            &dir.join("labeled_labels.npy"),
            "<i8",
            &[order.len() as u64],
        )?;
        let mut unl = NpyWriter::create(
            &dir.join("unlabeled.npy"),
            "<f4",
            &[n_unl, a.unlabeled_len, f],
        )?;
        let (mut li, mut ui) = (Index::default(), Index::default());
        let mut buf = Vec::new();
        let mut next = 0;
        for ((ep, starts), own) in s.episodes.iter().zip(&plans).zip(&owned) {
            let mine = order[next..]
                .iter()
                .take_while(|(e, _)| e.index == ep.index)
                .count();
            if starts.is_empty() && mine == 0 && own.is_none() {
                continue;
            }
            let labeled: Vec<Window> = order[next..next + mine]
                .iter()
                .map(|(_, ann)| windows::labeled(ep, ann, a.labeled_len))
                .collect();
            let unlabeled: Vec<Window> = starts
                .iter()
                .map(|&st| windows::unlabeled(ep, st, a.unlabeled_len))
                .collect();
            // Only the frames the windows cover, and one either side for their diffs.
            let all_w = || labeled.iter().chain(&unlabeled).flat_map(|w| &w.frames);
            let own_ends = || own.iter().flat_map(|&(a, b)| [a, b]);
            let lo = all_w().copied().chain(own_ends()).min().unwrap_or(ep.start);
            let hi = all_w().copied().chain(own_ends()).max().unwrap_or(ep.end);
            // Rows of those frames, read with a neighbour either side: a context frame's own
            // row (diff 0 at a read edge inside the episode) is never used by a window.
            let first = lo;
            let rows = stream::piece_rows(s, ep, lo, hi, a.block_order, a.scene_diff)?;
            if let Some((a, b)) = *own {
                for fr in a..=b {
                    buf.clear();
                    sel.row(&rows[(fr - first) as usize], &mut buf);
                    frames_out.push_f32(&buf)?;
                    frames_ix.push_i64s(&[ep.index as i64, fr as i64])?;
                }
            }
            let mut emit = |w: &Window, out: &mut NpyWriter, idx: &mut Index| -> Result<()> {
                buf.clear();
                for fr in &w.frames {
                    sel.row(&rows[(fr - first) as usize], &mut buf);
                }
                out.push_f32(&buf)?;
                idx.episode.push(ep.index as i64);
                idx.scene.push(ep.scene.letter());
                idx.first.push(w.frames[0] as i64); // the first real frame (padding repeats it)
                idx.last.push(*w.frames.last().unwrap() as i64);
                idx.pad.push(w.pad as i64);
                Ok(())
            };
            for ((_, ann), w) in order[next..next + mine].iter().zip(&labeled) {
                emit(w, &mut lab, &mut li)?;
                let tid = ann.task_id.ok_or_else(|| {
                    Error::msg(format!(
                        "annotation {}: unknown task {:?}",
                        ann.index, ann.task
                    ))
                })?;
                labels.push_i64(tid as i64)?;
                li.task.push(Some(ann.task.clone()));
                li.task_id.push(Some(tid as i32));
                li.instruction.push(Some(ann.instruction.clone()));
                li.annotation.push(Some(ann.index as i64));
            }
            next += mine;
            for w in &unlabeled {
                emit(w, &mut unl, &mut ui)?;
                ui.task.push(None);
                ui.task_id.push(None);
                ui.instruction.push(None);
                ui.annotation.push(None);
            }
        }
        written.push(lab.finish()?);
        written.push(labels.finish()?);
        written.push(unl.finish()?);
        written.push(frames_out.finish()?);
        written.push(frames_ix.finish()?);
        counts.insert(
            s.name.clone(),
            json!({"labeled": li.episode.len(), "unlabeled": ui.episode.len(), "frames": n_frames}),
        );
        written.push(li.npy(&dir.join("labeled_index.npy"))?);
        written.push(ui.npy(&dir.join("unlabeled_index.npy"))?);
        written.push(write_table(
            &dir.join("labeled_index.parquet"),
            li.batch(&s.name)?,
        )?);
        written.push(write_table(
            &dir.join("unlabeled_index.parquet"),
            ui.batch(&s.name)?,
        )?);
    }
    if a.skip_bad {
        written.push(super::write_problems(
            &root.join("problems.json"),
            &problems,
        )?);
    }
    let feats: Vec<_> = sel
        .cols
        .iter()
        .zip(&groups)
        .enumerate()
        .map(|(k, (&c, g))| json!({"index": k, "name": all[c].name, "group": g, "unit": all[c].unit, "source": all[c].source}))
        .collect();
    let doc = json!({
        "tool": "calvin-tool", "version": env!("CARGO_PKG_VERSION"),
        "source": ds.source_path().display().to_string(),
        "dtype": "float32", "layout": "[N, T, F], C order",
        "features": feats,
        "groups": a.features,
        "scene_diff": a.scene_diff,
        "block_order": a.block_order,
        "labeled": {"length": a.labeled_len, "anchor": "frames [end - T, end) of CALVIN's (start, end); padded at an episode start by repeating its first frame", "labels": "task id, CALVIN's order (34 classes)"},
        "unlabeled": {"length": a.unlabeled_len, "stride": a.stride, "keep_tail": a.keep_tail, "anchor": "starts at each episode's first frame; never across episodes; the tail is dropped unless keep_tail (padded by repeating the last frame)"},
        "tasks": crate::model::TASKS.to_vec(),
        // Each group's column names, and the thesis's default set: what a reader selects by.
        "group_columns": features::GROUPS.iter().map(|g| (g.to_string(), json!(features::group(g).unwrap_or_default().iter().map(|&c| all[c].name.clone()).collect::<Vec<_>>()))).collect::<serde_json::Map<_, _>>(),
        "default_groups": features::DEFAULT_GROUPS,
        "index_columns": INDEX_COLUMNS,
        "scenes": ["A", "B", "C", "D"],
        "frames": {"columns": FRAMES_INDEX_COLUMNS, "rows": "every frame of each split's episodes in episode order, features as in the windows (frames.npy float32 [n, F]; frames_index.npy int64 [n, 2])"},
        "split_fingerprints": splits.iter().map(|s| (s.name.clone(), json!(s.episodes_fingerprint()))).collect::<serde_json::Map<_, _>>(),
        "normalized": a.normalize.as_ref().map(|p| json!({"stats": p.display().to_string(), "mean": sel.mean, "std": sel.scale, "rule": "(x - mean) / std, std 0 -> 1"})),
        "counts": counts,
        "skip_bad": a.skip_bad,
        "problems": problems,
        "files": written.iter().map(|w| json!({"path": out.rel(Path::new(&w.path)), "rows": w.rows, "bytes": w.bytes})).collect::<Vec<_>>(),
    });
    let mut doc = doc;
    if let Some(sd) = shard_doc {
        doc["shard"] = sd;
    }
    out.write_manifest(SPEC.manifest, doc)?;
    out.commit()?;
    let root = out_dir.join("windows");
    super::report_skipped(&problems, &root.join("problems.json"));
    if !a.quiet {
        crate::note!(
            "wrote {} windows files and features.json ({} features) to {}",
            written.len(),
            sel.cols.len(),
            root.display()
        );
    }
    Ok(())
}

/// What makes two window shards parts of the same run (`merge` requires it equal).
fn fingerprint(a: &Request, root: &Path, sel: &Selection) -> serde_json::Value {
    json!({
        "command": "windows",
        "version": env!("CARGO_PKG_VERSION"),
        "source": std::fs::canonicalize(root).unwrap_or(root.to_path_buf()).display().to_string(),
        "features": a.features,
        "labeled_len": a.labeled_len,
        "unlabeled_len": a.unlabeled_len,
        "stride": a.stride,
        "keep_tail": a.keep_tail,
        "scene_diff": a.scene_diff,
        "block_order": a.block_order,
        "lang_folder": a.lang_folder,
        "normalize": {"mean": sel.mean, "std": sel.scale},
    })
}
