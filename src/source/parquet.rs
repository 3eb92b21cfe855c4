//! Our Parquet output read back: `OUT` of `calvin-tool convert` (with `parquet/frames/`,
//! `episodes.parquet`, `annotations.parquet`) becomes the same [`Dataset`] as its source.
//! Frames need the RSO schema (all state columns); an episode's rows are found through the
//! row groups' `episode` statistics, so reading one episode does not scan the whole split.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::{Float32Type, Float64Type, Int32Type, Int64Type};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::file::statistics::Statistics;

use super::{Dataset, FrameStore, LangFolder, Split, TaskEmbedding, SPLITS};
use crate::error::{Error, IoContext, Result};
use crate::model::{raw_scene_obs, task_id, Annotation, BlockOrder, Episode, Frame, Scene};
use crate::schema;

/// `OUT` of `calvin-tool convert` with Parquet in it (or its `parquet/` folder).
pub fn is_parquet_output(path: &Path) -> bool {
    root(path).is_some()
}

fn root(path: &Path) -> Option<PathBuf> {
    [path.join("parquet"), path.to_path_buf()]
        .into_iter()
        .find(|p| p.join("episodes.parquet").is_file() && p.join("frames").is_dir())
}

pub(crate) fn read_schema(path: &Path) -> Result<arrow::datatypes::SchemaRef> {
    let f = crate::fsx::open_input(path).at(path)?;
    Ok(ParquetRecordBatchReaderBuilder::try_new(f)
        .at(path)?
        .schema()
        .clone())
}

pub(crate) fn read_all(path: &Path) -> Result<Vec<RecordBatch>> {
    let f = crate::fsx::open_input(path).at(path)?;
    let b = ParquetRecordBatchReaderBuilder::try_new(f).at(path)?;
    b.build().at(path)?.map(|r| r.at(path)).collect()
}

/// The named top-level columns of a Parquet file only (the rest is not decoded).
pub(crate) fn read_columns(path: &Path, names: &[&str]) -> Result<Vec<RecordBatch>> {
    let f = crate::fsx::open_input(path).at(path)?;
    let b = ParquetRecordBatchReaderBuilder::try_new(f).at(path)?;
    let roots: Vec<usize> = names
        .iter()
        .map(|n| {
            b.schema()
                .index_of(n)
                .map_err(|_| Error::new(path, format!("has no column {n}")))
        })
        .collect::<Result<_>>()?;
    let mask = parquet::arrow::ProjectionMask::roots(b.parquet_schema(), roots);
    b.with_projection(mask)
        .build()
        .at(path)?
        .map(|r| r.at(path))
        .collect()
}

fn col<'a>(path: &Path, b: &'a RecordBatch, name: &str) -> Result<&'a dyn Array> {
    b.column_by_name(name)
        .map(|c| c.as_ref())
        .ok_or_else(|| Error::new(path, format!("no column {name:?}")))
}

fn strs(path: &Path, b: &RecordBatch, name: &str) -> Result<Vec<String>> {
    let c = col(path, b, name)?;
    let s = c
        .as_string_opt::<i32>()
        .ok_or_else(|| Error::new(path, format!("{name}: not a string column")))?;
    Ok((0..s.len()).map(|i| s.value(i).to_string()).collect())
}

pub(crate) fn ints(path: &Path, b: &RecordBatch, name: &str) -> Result<Vec<Option<i64>>> {
    let c = col(path, b, name)?;
    if let Some(a) = c.as_primitive_opt::<Int64Type>() {
        return Ok((0..a.len())
            .map(|i| a.is_valid(i).then(|| a.value(i)))
            .collect());
    }
    if let Some(a) = c.as_primitive_opt::<Int32Type>() {
        return Ok((0..a.len())
            .map(|i| a.is_valid(i).then(|| a.value(i) as i64))
            .collect());
    }
    Err(Error::new(path, format!("{name}: not an integer column")))
}

fn embeddings(path: &Path, b: &RecordBatch) -> Result<Option<Vec<Vec<f32>>>> {
    let Some(c) = b.column_by_name("embedding") else {
        return Ok(None);
    };
    let l = c
        .as_fixed_size_list_opt()
        .ok_or_else(|| Error::new(path, "embedding: not a fixed-size list"))?;
    let v = l
        .values()
        .as_primitive_opt::<Float32Type>()
        .ok_or_else(|| Error::new(path, "embedding: not float32"))?;
    let d = l.value_length() as usize;
    Ok(Some(
        (0..l.len())
            .map(|i| v.values()[i * d..(i + 1) * d].to_vec())
            .collect(),
    ))
}

pub fn open(path: &Path) -> Result<Dataset> {
    let pq = root(path)
        .ok_or_else(|| Error::new(path, "no parquet/episodes.parquet and parquet/frames/"))?;
    let ep_path = pq.join("episodes.parquet");
    let mut eps: BTreeMap<String, Vec<Episode>> = BTreeMap::new();
    for b in read_all(&ep_path)? {
        let (split, scene) = (strs(&ep_path, &b, "split")?, strs(&ep_path, &b, "scene")?);
        let (idx, first, last) = (
            ints(&ep_path, &b, "episode")?,
            ints(&ep_path, &b, "first_frame")?,
            ints(&ep_path, &b, "last_frame")?,
        );
        for i in 0..b.num_rows() {
            let sc = Scene::from_calvin(&scene[i])
                .ok_or_else(|| Error::new(&ep_path, format!("unknown scene {:?}", scene[i])))?;
            let (ix, a, z) = (idx[i], first[i], last[i]);
            let (Some(ix), Some(a), Some(z)) = (ix, a, z) else {
                return Err(Error::new(
                    &ep_path,
                    format!("row {i}: null episode or range"),
                ));
            };
            if ix < 0 || a < 0 || z < a {
                return Err(Error::new(
                    &ep_path,
                    format!("row {i}: episode {ix} [{a}, {z}] is not a valid range"),
                ));
            }
            let e = Episode {
                split: split[i].clone(),
                index: ix as usize,
                scene: sc,
                start: a as u64,
                end: z as u64,
            };
            eps.entry(e.split.clone()).or_default().push(e);
        }
    }
    let mut anns: BTreeMap<(String, String), Vec<Annotation>> = BTreeMap::new();
    let ann_path = pq.join("annotations.parquet");
    if ann_path.is_file() {
        for b in read_all(&ann_path)? {
            let (split, folder, task, text) = (
                strs(&ann_path, &b, "split")?,
                strs(&ann_path, &b, "lang_folder")?,
                strs(&ann_path, &b, "task")?,
                strs(&ann_path, &b, "instruction")?,
            );
            let (index, start, end, episode) = (
                ints(&ann_path, &b, "annotation")?,
                ints(&ann_path, &b, "indx_start")?,
                ints(&ann_path, &b, "indx_end")?,
                ints(&ann_path, &b, "episode")?,
            );
            let emb = embeddings(&ann_path, &b)?;
            for i in 0..b.num_rows() {
                anns.entry((split[i].clone(), folder[i].clone()))
                    .or_default()
                    .push(Annotation {
                        split: split[i].clone(),
                        lang_folder: folder[i].clone(),
                        index: index[i].unwrap_or(0) as usize,
                        task_id: task_id(&task[i]),
                        task: task[i].clone(),
                        instruction: text[i].clone(),
                        start: start[i].unwrap_or(0).max(0) as u64,
                        end: end[i].unwrap_or(0).max(0) as u64,
                        episode: episode[i].map(|e| e as usize),
                        embedding: emb.as_ref().map(|e| e[i].clone()),
                    });
            }
        }
    }
    let te_path = pq.join("task_embeddings.parquet");
    let mut task_emb: Option<(String, (usize, Vec<TaskEmbedding>))> = None;
    if te_path.is_file() {
        let mut rows = Vec::new();
        let mut folder = String::new();
        let mut dim = 0;
        for b in read_all(&te_path)? {
            let (f, task, text, index) = (
                strs(&te_path, &b, "lang_folder")?,
                strs(&te_path, &b, "task")?,
                strs(&te_path, &b, "instruction")?,
                ints(&te_path, &b, "index")?,
            );
            let emb = embeddings(&te_path, &b)?.unwrap_or_default();
            for i in 0..b.num_rows() {
                folder = f[i].clone();
                dim = emb[i].len();
                rows.push(TaskEmbedding {
                    task: task[i].clone(),
                    index: index[i].unwrap_or(0) as usize,
                    instruction: text[i].clone(),
                    embedding: emb[i].clone(),
                });
            }
        }
        task_emb = Some((folder, (dim, rows)));
    }

    let mut splits = Vec::new();
    let mut names: Vec<String> = eps.keys().cloned().collect();
    names.sort_by_key(|n| (SPLITS.iter().position(|s| s == n).unwrap_or(9), n.clone()));
    for name in names {
        // Checked before it becomes a path we read (Dataset::check_names checks every source).
        crate::fsx::check_name("split", &name).map_err(|e| Error::new(&ep_path, e))?;
        let mut episodes = eps.remove(&name).unwrap_or_default();
        episodes.sort_by_key(|e| e.index);
        for (i, w) in episodes.iter().enumerate() {
            let sorted = i == 0 || episodes[i - 1].end < w.start;
            if w.index != i || !sorted {
                return Err(Error::new(
                    &ep_path,
                    format!("{name}: episode {} [{}, {}] out of order or overlapping (expected index {i}, sorted by first frame)", w.index, w.start, w.end),
                ));
            }
        }
        let dir = pq.join("frames").join(format!("split={name}"));
        let mut parts: Vec<PathBuf> = std::fs::read_dir(&dir)
            .at(&dir)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension().is_some_and(|x| x == "parquet")
                    && !p.file_name().unwrap().to_string_lossy().starts_with('.')
            })
            .collect();
        parts.sort();
        // The ranges must account for exactly the rows the part files hold (their footers say
        // how many): every later allocation is then bounded by real data.
        let mut rows = 0u64;
        for p in &parts {
            let f = crate::fsx::open_input(p).at(p)?;
            let b = ParquetRecordBatchReaderBuilder::try_new(f).at(p)?;
            rows = rows.saturating_add(b.metadata().file_metadata().num_rows().max(0) as u64);
        }
        let claimed = episodes.iter().fold(0u64, |n, e| n.saturating_add(e.len()));
        if claimed != rows {
            return Err(Error::new(
                &dir,
                format!(
                    "{} episodes in {} claim {claimed} frames; the part files hold {rows} rows",
                    episodes.len(),
                    ep_path.display()
                ),
            ));
        }
        let lang: Vec<LangFolder> = anns
            .iter()
            .filter(|((s, _), _)| *s == name)
            .map(|((_, folder), a)| LangFolder {
                name: folder.clone(),
                annotations: a.clone(),
                emb_dim: a
                    .first()
                    .and_then(|x| x.embedding.as_ref().map(|e| e.len())),
                task_embeddings: task_emb
                    .as_ref()
                    .filter(|(f, _)| f == folder && name == "validation")
                    .map(|(_, t)| t.clone()),
            })
            .collect();
        splits.push(Split {
            name: name.clone(),
            dir: dir.clone(),
            rows: episodes.iter().map(|e| (e.start, e.end)).collect(),
            frame_files: Vec::new(),
            episodes,
            ep_lens: None,
            scene_info: None,
            lang,
            has_statistics: false,
            problems: vec![],
            missing: Vec::new(),
            warnings: Vec::new(),
            notes: vec![],
            incomplete: vec![],
            tree: Default::default(),
            store: FrameStore::Parquet(parts),
        });
    }
    Ok(Dataset {
        root: path.to_path_buf(),
        splits,
    })
}

/// The frames of episode `ep` from the split's part files, `scene_obs` back in CALVIN's slots.
pub fn read_episode(parts: &[PathBuf], ep: &Episode) -> Result<Vec<Frame>> {
    let ro: Vec<String> = schema::ro().into_iter().map(|f| f.name).collect();
    let act: Vec<String> = schema::action().into_iter().map(|f| f.name).collect();
    let rel: Vec<String> = schema::rel_action().into_iter().map(|f| f.name).collect();
    let mut out = Vec::with_capacity(ep.len() as usize);
    for path in parts {
        let f = crate::fsx::open_input(path).at(path)?;
        let b = ParquetRecordBatchReaderBuilder::try_new(f).at(path)?;
        let meta = b.metadata().clone();
        let schema = b.schema().clone();
        let ep_col = schema
            .index_of("episode")
            .map_err(|_| Error::new(path, "no episode column"))?;
        // Row groups whose episode range holds this episode (statistics are written for ints).
        let groups: Vec<usize> = (0..meta.num_row_groups())
            .filter(|&g| match meta.row_group(g).column(ep_col).statistics() {
                Some(Statistics::Int64(s)) => match (s.min_opt(), s.max_opt()) {
                    (Some(&lo), Some(&hi)) => lo <= ep.index as i64 && ep.index as i64 <= hi,
                    _ => true,
                },
                _ => true,
            })
            .collect();
        if groups.is_empty() {
            continue;
        }
        let order = if schema.field_with_name("red_block_pos_x").is_ok() {
            BlockOrder::Colour
        } else if schema.field_with_name("slot0_block_pos_x").is_ok() {
            BlockOrder::Raw
        } else {
            return Err(Error::new(
                path,
                "frames lack the SO columns: windows, stats and split need `convert --schema rso`",
            ));
        };
        let so: Vec<String> = schema::so(order).into_iter().map(|f| f.name).collect();
        let reader = b.with_row_groups(groups).build().at(path)?;
        for batch in reader {
            let batch = batch.at(path)?;
            let epv = ints(path, &batch, "episode")?;
            let frame = ints(path, &batch, "frame")?;
            let get = |names: &[String]| -> Result<Vec<&[f64]>> {
                names
                    .iter()
                    .map(|n| {
                        let c = col(path, &batch, n)?;
                        c.as_primitive_opt::<Float64Type>()
                            .map(|a| a.values().as_ref())
                            .ok_or_else(|| Error::new(path, format!("{n}: not float64")))
                    })
                    .collect()
            };
            let (c_ro, c_so, c_act, c_rel) = (get(&ro)?, get(&so)?, get(&act)?, get(&rel)?);
            for i in 0..batch.num_rows() {
                if epv[i] != Some(ep.index as i64) {
                    continue;
                }
                let mut f = Frame {
                    frame: frame[i].unwrap_or(0) as u64,
                    robot_obs: [0.0; 15],
                    scene_obs: [0.0; 24],
                    actions: [0.0; 7],
                    rel_actions: [0.0; 7],
                };
                for (k, c) in c_ro.iter().enumerate() {
                    f.robot_obs[k] = c[i];
                }
                for (k, c) in c_act.iter().enumerate() {
                    f.actions[k] = c[i];
                }
                for (k, c) in c_rel.iter().enumerate() {
                    f.rel_actions[k] = c[i];
                }
                let mut s = [0.0; 24];
                for (k, c) in c_so.iter().enumerate() {
                    s[k] = c[i];
                }
                f.scene_obs = raw_scene_obs(&s, ep.scene, order);
                out.push(f);
            }
        }
    }
    if out.len() as u64 != ep.len() || out.iter().zip(ep.start..).any(|(f, w)| f.frame != w) {
        return Err(Error::msg(format!(
            "{}: episode {} rows are not frames {}..={} in order",
            parts
                .first()
                .map_or("?".into(), |p| p.display().to_string()),
            ep.index,
            ep.start,
            ep.end
        )));
    }
    Ok(out)
}
