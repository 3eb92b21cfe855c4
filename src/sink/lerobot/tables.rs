//! The metadata tables of a LeRobot dataset: `meta/episodes/`, `meta/tasks.parquet`, and our
//! `meta/calvin_annotations.parquet`.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, Float64Array, Int64Array, ListArray, RecordBatch, StringArray,
};
use arrow::buffer::OffsetBuffer;
use arrow::datatypes::{DataType, Field, Schema};
use serde_json::json;

use super::episodes::Plan;
use super::{item, mib, stats, At, EpisodeRow, Feature, Kind, Options, FPS, VIDEOS};
use crate::error::{Error, Result};
use crate::sink::parquet::write_table;
use crate::sink::Written;
use crate::source::Split;

/// A list-of-lists column of f64 whose inner shape is `[n]`, or `[n, 1, 1]` for images.
fn stat_column(values: Vec<Vec<f64>>, image: bool) -> ArrayRef {
    let lens: Vec<usize> = values.iter().map(|v| v.len()).collect();
    let flat: Vec<f64> = values.into_iter().flatten().collect();
    let mut inner: ArrayRef = Arc::new(Float64Array::from(flat));
    if image {
        // [[x]] per value: two list levels of one element each.
        for _ in 0..2 {
            let n = inner.len();
            let dt = inner.data_type().clone();
            inner = Arc::new(ListArray::new(
                item(dt),
                OffsetBuffer::from_lengths(std::iter::repeat_n(1, n)),
                inner,
                None,
            ));
        }
    }
    let dt = inner.data_type().clone();
    Arc::new(ListArray::new(
        item(dt),
        OffsetBuffer::from_lengths(lens),
        inner,
        None,
    ))
}

fn int_col(v: impl IntoIterator<Item = u64>) -> ArrayRef {
    Arc::new(Int64Array::from_iter_values(
        v.into_iter().map(|x| x as i64),
    ))
}

/// meta/episodes/chunk-XXX/file-XXX.parquet: rolled at the data file size limit. Finished
/// episodes are written in row groups of [`EPISODE_BATCH`] and their statistics then dropped,
/// so memory holds one batch of them, not every episode's (40,000 annotation episodes held
/// 180 MB of statistics, and one 100 MB file's worth as one row group took 220 MB to write).
pub(super) struct EpisodesTable {
    base: PathBuf,
    per_file: usize,
    at: At,
    /// The dataset's episode index of `rows[0]` (a shard's first episode).
    offset: usize,
    /// Rows before this one are written.
    first: usize,
    /// Rows in the open file.
    in_file: usize,
    writer: Option<crate::sink::parquet::TableWriter>,
    written: Vec<Written>,
}

/// Episode rows per row group of the episodes table.
pub(super) const EPISODE_BATCH: usize = 1024;

impl EpisodesTable {
    pub fn new(base: &Path, feats: &[Feature], o: &Options, offset: usize) -> EpisodesTable {
        // Uncompressed bytes per row: the stats dominate (10 values per dimension, 8 bytes each).
        let dims: usize = feats
            .iter()
            .map(|f| match f.kind {
                Kind::Vector(n) => n,
                Kind::Video(_) => 3,
                _ => 1,
            })
            .sum();
        let per_file =
            ((mib(o.data_files_size_in_mb) / (dims as f64 * 80.0 + 400.0)) as usize).max(1);
        // Files hold `per_file` episodes each, so a shard knows the file of its first one.
        EpisodesTable {
            base: base.to_path_buf(),
            per_file,
            at: super::nth((offset / per_file) as u64, o.chunks_size),
            offset,
            first: 0,
            in_file: offset % per_file,
            writer: None,
            written: Vec::new(),
        }
    }

    /// `rows` are every episode so far, all finished: write each complete batch.
    pub fn add(&mut self, feats: &[Feature], rows: &mut [EpisodeRow], o: &Options) -> Result<()> {
        self.write_while(feats, rows, o, EPISODE_BATCH)
    }

    pub fn finish(
        mut self,
        feats: &[Feature],
        rows: &mut [EpisodeRow],
        o: &Options,
    ) -> Result<Vec<Written>> {
        self.write_while(feats, rows, o, 1)?;
        if let Some(w) = self.writer.take() {
            self.written.push(w.finish()?);
        }
        Ok(self.written)
    }

    /// Write batches (up to the batch size and the file's end) while `min` rows are waiting.
    fn write_while(
        &mut self,
        feats: &[Feature],
        rows: &mut [EpisodeRow],
        o: &Options,
        min: usize,
    ) -> Result<()> {
        loop {
            let waiting = rows.len() - self.first;
            let room = self.per_file - self.in_file;
            if waiting < min.min(room) || waiting == 0 {
                return Ok(());
            }
            let n = waiting.min(EPISODE_BATCH).min(room);
            let (a, b) = (self.first, self.first + n);
            self.write(feats, &mut rows[a..b], o)?;
        }
    }

    fn write(&mut self, feats: &[Feature], part: &mut [EpisodeRow], o: &Options) -> Result<()> {
        let (first, at, base) = (self.offset + self.first, self.at, &self.base);
        let mut fields: Vec<Field> = Vec::new();
        let mut cols: Vec<ArrayRef> = Vec::new();
        let mut push = |name: String, a: ArrayRef| {
            fields.push(Field::new(name, a.data_type().clone(), true));
            cols.push(a);
        };
        push(
            "episode_index".into(),
            int_col((first..first + part.len()).map(|i| i as u64)),
        );
        let tasks = part.iter().map(|r| r.tasks.clone());
        let lens: Vec<usize> = part.iter().map(|r| r.tasks.len()).collect();
        let flat: Vec<String> = tasks.flatten().collect();
        push(
            "tasks".into(),
            Arc::new(ListArray::new(
                item(DataType::Utf8),
                OffsetBuffer::from_lengths(lens),
                Arc::new(StringArray::from(flat)),
                None,
            )),
        );
        push("length".into(), int_col(part.iter().map(|r| r.length)));
        push(
            "data/chunk_index".into(),
            int_col(part.iter().map(|r| r.data.chunk)),
        );
        push(
            "data/file_index".into(),
            int_col(part.iter().map(|r| r.data.file)),
        );
        push(
            "dataset_from_index".into(),
            int_col(part.iter().map(|r| r.from)),
        );
        push(
            "dataset_to_index".into(),
            int_col(part.iter().map(|r| r.from + r.length)),
        );
        for (c, (key, _)) in VIDEOS.iter().enumerate().take(part[0].videos.len()) {
            push(
                format!("videos/{key}/chunk_index"),
                int_col(part.iter().map(|r| r.videos[c].0.chunk)),
            );
            push(
                format!("videos/{key}/file_index"),
                int_col(part.iter().map(|r| r.videos[c].0.file)),
            );
            push(
                format!("videos/{key}/from_timestamp"),
                Arc::new(Float64Array::from_iter_values(
                    part.iter().map(|r| r.videos[c].1),
                )),
            );
            push(
                format!("videos/{key}/to_timestamp"),
                Arc::new(Float64Array::from_iter_values(
                    part.iter()
                        .map(|r| r.videos[c].1 + r.length as f64 / FPS as f64),
                )),
            );
        }
        push(
            "meta/episodes/chunk_index".into(),
            int_col(part.iter().map(|_| at.chunk)),
        );
        push(
            "meta/episodes/file_index".into(),
            int_col(part.iter().map(|_| at.file)),
        );
        push(
            "calvin/recording".into(),
            int_col(part.iter().map(|r| r.recording as u64)),
        );
        push(
            "calvin/scene".into(),
            Arc::new(StringArray::from_iter_values(part.iter().map(|r| r.scene))),
        );
        push(
            "calvin/first_frame".into(),
            int_col(part.iter().map(|r| r.first_frame)),
        );
        push(
            "calvin/last_frame".into(),
            int_col(part.iter().map(|r| r.last_frame)),
        );
        push(
            "calvin/annotation".into(),
            Arc::new(Int64Array::from_iter(
                part.iter().map(|r| r.annotation.map(|a| a as i64)),
            )),
        );
        for (fi, f) in feats.iter().enumerate() {
            let image = matches!(f.kind, Kind::Video(_));
            for (si, stat) in stats::STATS.iter().enumerate() {
                let name = format!("stats/{}/{stat}", f.name);
                if *stat == "count" {
                    let lens = vec![1usize; part.len()];
                    let vals = part.iter().map(|r| r.stats[fi].get(si)[0] as i64);
                    push(
                        name,
                        Arc::new(ListArray::new(
                            item(DataType::Int64),
                            OffsetBuffer::from_lengths(lens),
                            Arc::new(Int64Array::from_iter_values(vals)),
                            None,
                        )),
                    );
                } else {
                    let vals = part.iter().map(|r| r.stats[fi].get(si).to_vec()).collect();
                    push(name, stat_column(vals, image));
                }
            }
        }
        let schema = Arc::new(Schema::new(fields));
        let batch = RecordBatch::try_new(schema, cols)
            .map_err(|e| Error::msg(format!("internal error: episodes batch: {e}")))?;
        if self.writer.is_none() {
            let p = at.path(base, "parquet");
            let dir = p.parent().expect("chunk folder");
            crate::fsx::create_dir_all(dir)?;
            self.writer = Some(crate::sink::parquet::TableWriter::create(
                &p,
                batch.schema(),
                EPISODE_BATCH,
            )?);
        }
        self.writer.as_mut().expect("open").write(&batch)?;
        for r in part.iter_mut() {
            r.stats = Vec::new();
        }
        self.first += part.len();
        self.in_file += part.len();
        if self.in_file == self.per_file {
            self.written
                .push(self.writer.take().expect("open").finish()?);
            self.at = at.next(o.chunks_size);
            self.in_file = 0;
        }
        Ok(())
    }
}

/// meta/tasks.parquet as pandas writes a frame indexed by `task`: the text is the index.
pub(super) fn write_tasks(path: &Path, tasks: &[String]) -> Result<Written> {
    let pandas = json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": null},
        ],
        "creator": {"library": "calvin-tool", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.3",
    });
    let schema = Schema::new(vec![
        Field::new("task_index", DataType::Int64, true),
        Field::new("task", DataType::Utf8, true),
    ])
    .with_metadata(std::collections::HashMap::from([(
        "pandas".to_string(),
        pandas.to_string(),
    )]));
    let batch = RecordBatch::try_new(
        Arc::new(schema),
        vec![
            int_col(0..tasks.len() as u64),
            Arc::new(StringArray::from_iter_values(tasks)),
        ],
    )
    .map_err(|e| Error::msg(format!("internal error: tasks batch: {e}")))?;
    write_table(path, batch)
}

/// meta/calvin_annotations.parquet: every annotation window of the split and the rows it
/// covers, in both layouts (the recordings layout keeps only one task per frame).
pub(super) fn write_annotations(
    path: &Path,
    s: &Split,
    plan: &Plan,
    rows: &[EpisodeRow],
) -> Result<Written> {
    // The episode holding each annotation's frames: its own (annotations layout) or its
    // recording's.
    let mut by_recording = vec![None; s.episodes.len()];
    let mut by_annotation = std::collections::HashMap::new();
    for (k, r) in rows.iter().enumerate() {
        match r.annotation {
            Some(i) => {
                by_annotation.insert(i, k);
            }
            None => by_recording[r.recording] = Some(k),
        }
    }
    let homes: Vec<Option<usize>> = plan
        .annotations
        .iter()
        .map(|a| {
            by_annotation
                .get(&a.index)
                .copied()
                .or_else(|| a.episode.and_then(|e| by_recording[e]))
        })
        .collect();
    let from = |a: &crate::model::Annotation, h: Option<usize>| {
        h.map(|h| (rows[h].from + a.start - rows[h].first_frame) as i64)
    };
    let anns = &plan.annotations;
    let schema = Schema::new(vec![
        Field::new("annotation", DataType::Int64, false),
        Field::new("task", DataType::Utf8, false),
        Field::new("instruction", DataType::Utf8, false),
        Field::new("start_frame", DataType::Int64, false),
        Field::new("end_frame", DataType::Int64, false),
        Field::new("recording", DataType::Int64, true),
        Field::new("episode_index", DataType::Int64, true),
        Field::new("dataset_from_index", DataType::Int64, true),
        Field::new("dataset_to_index", DataType::Int64, true),
    ]);
    let batch = RecordBatch::try_new(
        Arc::new(schema),
        vec![
            int_col(anns.iter().map(|a| a.index as u64)),
            Arc::new(StringArray::from_iter_values(anns.iter().map(|a| &a.task))),
            Arc::new(StringArray::from_iter_values(
                anns.iter().map(|a| &a.instruction),
            )),
            int_col(anns.iter().map(|a| a.start)),
            int_col(anns.iter().map(|a| a.end)),
            Arc::new(Int64Array::from_iter(
                anns.iter().map(|a| a.episode.map(|e| e as i64)),
            )),
            Arc::new(Int64Array::from_iter(
                homes.iter().map(|h| h.map(|h| h as i64)),
            )),
            Arc::new(Int64Array::from_iter(
                anns.iter().zip(&homes).map(|(a, &h)| from(a, h)),
            )),
            Arc::new(Int64Array::from_iter(
                anns.iter()
                    .zip(&homes)
                    .map(|(a, &h)| from(a, h).map(|f| f + (a.end - a.start) as i64)),
            )),
        ],
    )
    .map_err(|e| Error::msg(format!("internal error: annotations batch: {e}")))?;
    write_table(path, batch)
}

/// The episodes' table in either layout.
pub(super) enum Table {
    V30(Box<EpisodesTable>),
    V21(EpisodesJsonl),
}

impl Table {
    pub fn add(&mut self, feats: &[Feature], rows: &mut [EpisodeRow], o: &Options) -> Result<()> {
        match self {
            Table::V30(t) => t.add(feats, rows, o),
            Table::V21(t) => t.add(feats, rows),
        }
    }

    pub fn finish(
        self,
        feats: &[Feature],
        rows: &mut [EpisodeRow],
        o: &Options,
    ) -> Result<Vec<Written>> {
        match self {
            Table::V30(t) => t.finish(feats, rows, o),
            Table::V21(t) => t.finish(feats, rows),
        }
    }
}

/// v2.1's `meta/episodes.jsonl` (`episode_index`, `tasks`, `length`) and
/// `meta/episodes_stats.jsonl` (`episode_index`, `stats`: each feature's statistics, which
/// lerobot 0.3.3 aggregates into the dataset's): a line per episode, written as episodes end.
pub(super) struct EpisodesJsonl {
    /// (final path, temporary path, file) of each.
    files: Vec<(PathBuf, PathBuf, std::io::BufWriter<std::fs::File>)>,
    meta: PathBuf,
    offset: usize,
    first: usize,
}

impl EpisodesJsonl {
    pub fn new(meta: &Path, offset: usize) -> EpisodesJsonl {
        EpisodesJsonl {
            files: Vec::new(),
            meta: meta.to_path_buf(),
            offset,
            first: 0,
        }
    }

    fn open(&mut self) -> Result<()> {
        if self.files.is_empty() {
            crate::fsx::create_dir_all(&self.meta)?;
            for name in ["episodes.jsonl", "episodes_stats.jsonl"] {
                let path = self.meta.join(name);
                let tmp = crate::sink::temp_name(&path);
                let f = crate::fsx::create_new(&tmp)?;
                self.files
                    .push((path, tmp, std::io::BufWriter::with_capacity(1 << 16, f)));
            }
        }
        Ok(())
    }

    pub fn add(&mut self, feats: &[Feature], rows: &mut [EpisodeRow]) -> Result<()> {
        use std::io::Write;
        self.open()?;
        for r in rows[self.first..].iter_mut() {
            let e = self.offset + self.first;
            let ep = json!({"episode_index": e, "tasks": r.tasks, "length": r.length});
            let mut st = serde_json::Map::new();
            for (fi, f) in feats.iter().enumerate() {
                let image = matches!(f.kind, Kind::Video(_));
                let summary: Vec<(&str, Vec<f64>)> = stats::STATS
                    .iter()
                    .enumerate()
                    .map(|(si, name)| (*name, r.stats[fi].get(si).to_vec()))
                    .collect();
                st.insert(f.name.to_string(), stats::to_json(&summary, image));
            }
            let line = json!({"episode_index": e, "stats": st});
            for ((_, tmp, w), v) in self.files.iter_mut().zip([ep, line]) {
                writeln!(w, "{v}").map_err(|err| Error::new(&*tmp, err.to_string()))?;
            }
            r.stats = Vec::new();
            self.first += 1;
        }
        Ok(())
    }

    pub fn finish(mut self, feats: &[Feature], rows: &mut [EpisodeRow]) -> Result<Vec<Written>> {
        use std::io::Write;
        self.add(feats, rows)?;
        let mut out = Vec::new();
        for (path, tmp, mut w) in self.files {
            w.flush().map_err(|e| Error::new(&tmp, e.to_string()))?;
            drop(w);
            std::fs::rename(&tmp, &path).map_err(|e| Error::new(&path, e.to_string()))?;
            out.push(Written::of(&path, self.first as u64)?);
        }
        Ok(out)
    }
}

/// v2.1's `meta/tasks.jsonl`: `{"task_index": i, "task": text}` a line.
pub(super) fn write_tasks_jsonl(path: &Path, tasks: &[String]) -> Result<Written> {
    let mut text = String::new();
    for (i, t) in tasks.iter().enumerate() {
        text += &json!({"task_index": i, "task": t}).to_string();
        text.push('\n');
    }
    crate::sink::write_text(path, &text)?;
    Written::of(path, tasks.len() as u64)
}
