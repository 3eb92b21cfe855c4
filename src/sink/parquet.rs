//! Parquet tables (arrow-rs): frames, episodes, annotations, task embeddings.
//!
//! Floats are written without dictionaries and with BYTE_STREAM_SPLIT, zstd(3): measured in
//! docs/spec/crates.md at -35 % size and 3.5x faster reads than the defaults for
//! sensor-like float data. Page statistics stay on.

use std::collections::HashMap;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    ArrayRef, FixedSizeListArray, Float32Array, Float64Array, Int32Array, Int64Array, RecordBatch,
    StringArray,
};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::arrow_writer::{
    compute_leaves, ArrowColumnChunk, ArrowColumnWriter, ArrowRowGroupWriterFactory,
};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, Encoding, ZstdLevel};
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::types::ColumnPath;

use super::output::{WriteBehind, WRITE_BEHIND_APPEND};
use super::{temp_name, Written};
use crate::derive::features::WIDTH;
use crate::error::{Error, IoContext, Result};
use crate::model::{Annotation, BlockOrder, Episode, Scene};
use crate::schema::{self, DiffDirection, ObsSchema};
use crate::source::TaskEmbedding;

fn meta(unit: &str, source: &str) -> HashMap<String, String> {
    HashMap::from([
        ("unit".to_string(), unit.to_string()),
        ("source".to_string(), source.to_string()),
    ])
}

fn field(name: &str, dt: DataType, nullable: bool, unit: &str, source: &str) -> Field {
    Field::new(name, dt, nullable).with_metadata(meta(unit, source))
}

/// What a frames table holds: observation columns, block order, scene-diff convention.
#[derive(Debug, Clone, Copy)]
pub struct FrameLayout {
    pub obs: ObsSchema,
    pub order: BlockOrder,
    pub diff: DiffDirection,
}

/// The f64 fields of a frame row after the identity columns, in column order.
pub fn frame_value_fields(l: FrameLayout) -> Vec<schema::Field> {
    let (obs, order) = (l.obs, l.order);
    let mut v = Vec::new();
    if obs.has_ro() {
        v.extend(schema::ro());
    }
    if obs.has_so() {
        v.extend(schema::so(order));
    }
    v.extend(schema::action());
    v.extend(schema::rel_action());
    if obs.has_so() {
        v.extend(schema::diff(order, l.diff, false));
        v.extend(schema::diff(order, l.diff, true));
    }
    v
}

/// File-level metadata every frames file carries.
pub fn frames_metadata(l: FrameLayout) -> HashMap<String, String> {
    let (obs, order) = (l.obs, l.order);
    let slots = serde_json::json!({
        "A": ["pink", "blue", "red"], "B": ["red", "blue", "pink"],
        "C": ["blue", "red", "pink"], "D": ["red", "blue", "pink"],
    });
    HashMap::from([
        ("calvin_tool.version".into(), env!("CARGO_PKG_VERSION").into()),
        ("calvin_tool.table".into(), "frames".into()),
        ("calvin_tool.schema".into(), obs.name().into()),
        ("calvin_tool.block_order".into(), match order {
            BlockOrder::Colour => "colour: red, blue, pink in every scene (CALVIN slots reordered by scene)".into(),
            BlockOrder::Raw => "raw: CALVIN's stored slot order (slotN_block_*), which differs per scene".into(),
        }),
        ("calvin_tool.calvin_slot_colours".into(), slots.to_string()),
        ("calvin_tool.scene_diff".into(), match l.diff {
            DiffDirection::Backward => "backward: diff_t = so_t - so_{t-1}, 0 at an episode's first frame, angles wrapped to (-pi, pi]",
            DiffDirection::Forward => "forward: fdiff_t = so_{t+1} - so_t, 0 at an episode's last frame, angles wrapped to (-pi, pi]",
        }.into()),
        ("calvin_tool.timestamp".into(), "nominal 30 Hz: frame / 30 seconds (CALVIN stores no clock)".into()),
    ])
}

pub fn frames_schema(l: FrameLayout) -> SchemaRef {
    let mut fields = vec![
        field(
            "split",
            DataType::Utf8,
            false,
            "",
            "training or validation folder",
        ),
        field(
            "scene",
            DataType::Utf8,
            false,
            "",
            "scene_info.npy (validation: D)",
        ),
        field(
            "episode",
            DataType::Int64,
            false,
            "",
            "index of the recording in ep_start_end_ids.npy, sorted by start",
        ),
        field(
            "frame",
            DataType::Int64,
            false,
            "",
            "global frame id: episode_XXXXXXX.npz",
        ),
        field(
            "timestamp",
            DataType::Float64,
            false,
            "s",
            "frame / 30 (nominal 30 Hz)",
        ),
    ];
    for f in frame_value_fields(l) {
        fields.push(field(&f.name, DataType::Float64, false, &f.unit, &f.source));
    }
    Arc::new(Schema::new_with_metadata(fields, frames_metadata(l)))
}

pub fn episodes_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        field("split", DataType::Utf8, false, "", ""),
        field(
            "episode",
            DataType::Int64,
            false,
            "",
            "index within the split, sorted by first frame",
        ),
        field(
            "scene",
            DataType::Utf8,
            false,
            "",
            "scene_info.npy (validation: D)",
        ),
        field(
            "first_frame",
            DataType::Int64,
            false,
            "",
            "ep_start_end_ids.npy start (inclusive)",
        ),
        field(
            "last_frame",
            DataType::Int64,
            false,
            "",
            "ep_start_end_ids.npy end (inclusive)",
        ),
        field(
            "length",
            DataType::Int64,
            false,
            "frames",
            "last_frame - first_frame + 1",
        ),
    ]))
}

fn emb_type(dim: i32) -> DataType {
    DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, false)), dim)
}

pub fn annotations_schema(dim: Option<i32>) -> SchemaRef {
    let mut f = vec![
        field("split", DataType::Utf8, false, "", ""),
        field(
            "lang_folder",
            DataType::Utf8,
            false,
            "",
            "lang_annotations or lang_<model>",
        ),
        field(
            "annotation",
            DataType::Int64,
            false,
            "",
            "index in auto_lang_ann.npy",
        ),
        field("task", DataType::Utf8, false, "", "language.task"),
        field(
            "task_id",
            DataType::Int32,
            true,
            "",
            "CALVIN's enumeration order of new_playtable_tasks.yaml",
        ),
        field("instruction", DataType::Utf8, false, "", "language.ann"),
        field(
            "indx_start",
            DataType::Int64,
            false,
            "",
            "info.indx[i][0], raw",
        ),
        field(
            "indx_end",
            DataType::Int64,
            false,
            "",
            "info.indx[i][1], raw (exclusive)",
        ),
        field(
            "first_frame",
            DataType::Int64,
            false,
            "",
            "indx_start: frames [start, end)",
        ),
        field(
            "last_frame",
            DataType::Int64,
            false,
            "",
            "indx_end - 1 (inclusive)",
        ),
        field(
            "episode",
            DataType::Int64,
            true,
            "",
            "episode holding [start, end)",
        ),
    ];
    if let Some(d) = dim {
        f.push(field(
            "embedding",
            emb_type(d),
            false,
            "",
            "language.emb[i][0] (float32)",
        ));
    }
    Arc::new(Schema::new(f))
}

pub fn task_embeddings_schema(dim: i32) -> SchemaRef {
    Arc::new(Schema::new(vec![
        field("lang_folder", DataType::Utf8, false, "", ""),
        field("task", DataType::Utf8, false, "", "key of embeddings.npy"),
        field(
            "task_id",
            DataType::Int32,
            true,
            "",
            "CALVIN's enumeration order",
        ),
        field(
            "index",
            DataType::Int64,
            false,
            "",
            "row within the task's emb",
        ),
        field("instruction", DataType::Utf8, false, "", "ann[index]"),
        field(
            "embedding",
            emb_type(dim),
            false,
            "",
            "emb[index][0] (float32)",
        ),
    ]))
}

fn props(schema: &Schema, row_group_rows: usize) -> WriterProperties {
    let mut b = WriterProperties::builder()
        .set_compression(Compression::ZSTD(
            ZstdLevel::try_new(3).expect("valid level"),
        ))
        .set_dictionary_enabled(false)
        .set_statistics_enabled(EnabledStatistics::Page)
        .set_max_row_group_row_count(Some(row_group_rows));
    for f in schema.fields() {
        let col = ColumnPath::from(f.name().as_str());
        b = match f.data_type() {
            DataType::Float64 | DataType::Float32 => {
                b.set_column_encoding(col, Encoding::BYTE_STREAM_SPLIT)
            }
            DataType::Utf8 => b.set_column_dictionary_enabled(col, true),
            _ => b,
        };
    }
    b.build()
}

type Sink = BufWriter<WriteBehind>;

/// One Parquet file being written under its temporary name, a row group at a time through
/// `parquet`'s column writers (what its `ArrowWriter` does, byte for byte). The last row group is
/// encoded column by column on the rayon pool: the earlier ones are encoded while the frames are
/// read and both cores are busy anyway, but the last is encoded after every frame is in, with
/// one core idle (~8 ms of a 20,000-frame state-only run's tail; docs/BENCHMARKS.md).
pub struct TableWriter {
    final_path: PathBuf,
    tmp: PathBuf,
    writer: Option<SerializedFileWriter<Sink>>,
    factory: ArrowRowGroupWriterFactory,
    schema: SchemaRef,
    row_group_rows: usize,
    /// The row group being filled: a writer per leaf column, and its rows so far.
    group: Option<(Vec<ArrowColumnWriter>, usize)>,
    groups: usize,
    rows: u64,
}

/// A writer dropped before `finish` (an error elsewhere) removes its temporary file.
impl Drop for TableWriter {
    fn drop(&mut self) {
        if self.writer.is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

impl TableWriter {
    pub fn create(path: &Path, schema: SchemaRef, row_group_rows: usize) -> Result<Self> {
        let tmp = temp_name(path);
        let file = crate::fsx::create_new(&tmp)?;
        let p = props(&schema, row_group_rows);
        // parquet's own 8 KiB buffer would make ~1,300 write calls per 10 MB file. The file is
        // flushed as the row groups come (`WriteBehind`), so the commit's fsync has little left.
        let file =
            BufWriter::with_capacity(1 << 20, WriteBehind::with_step(file, WRITE_BEHIND_APPEND));
        // The `ArrowWriter` makes the file's header and the schema its footer carries; nothing
        // is written yet, so handing over to its lower level flushes nothing.
        let (writer, factory) = ArrowWriter::try_new(file, schema.clone(), Some(p))
            .and_then(ArrowWriter::into_serialized_writer)
            .at(&tmp)?;
        Ok(TableWriter {
            final_path: path.to_path_buf(),
            tmp,
            writer: Some(writer),
            factory,
            schema,
            row_group_rows: row_group_rows.max(1),
            group: None,
            groups: 0,
            rows: 0,
        })
    }

    /// Append a batch, closing each row group as it fills (and cutting the batch there).
    pub fn write(&mut self, batch: &RecordBatch) -> Result<()> {
        let mut at = 0;
        while at < batch.num_rows() {
            if self.group.is_none() {
                let writers = self
                    .factory
                    .create_column_writers(self.groups)
                    .at(&self.tmp)?;
                self.group = Some((writers, 0));
            }
            let (writers, filled) = self.group.as_mut().expect("just made");
            let take = (self.row_group_rows - *filled).min(batch.num_rows() - at);
            let part = batch.slice(at, take);
            let mut leaf = 0;
            for (field, column) in self.schema.fields().iter().zip(part.columns()) {
                for l in compute_leaves(field, column).at(&self.tmp)? {
                    writers[leaf].write(&l).at(&self.tmp)?;
                    leaf += 1;
                }
            }
            *filled += take;
            at += take;
            self.rows += take as u64;
            if *filled == self.row_group_rows {
                self.close_group(false)?;
            }
        }
        Ok(())
    }

    /// Encode the row group's columns (each its own pages, compression and statistics; in
    /// parallel when `parallel`) and append them to the file in column order.
    fn close_group(&mut self, parallel: bool) -> Result<()> {
        let Some((writers, _)) = self.group.take() else {
            return Ok(());
        };
        let chunks: parquet::errors::Result<Vec<ArrowColumnChunk>> = if parallel {
            use rayon::prelude::*;
            writers
                .into_par_iter()
                .map(ArrowColumnWriter::close)
                .collect()
        } else {
            writers.into_iter().map(ArrowColumnWriter::close).collect()
        };
        let chunks = chunks.at(&self.tmp)?;
        let writer = self.writer.as_mut().expect("not finished");
        let mut group = writer.next_row_group().at(&self.tmp)?;
        for c in chunks {
            c.append_to_row_group(&mut group).at(&self.tmp)?;
        }
        group.close().at(&self.tmp)?;
        self.groups += 1;
        Ok(())
    }

    pub fn finish(mut self) -> Result<Written> {
        self.close_group(true)?;
        // into_inner writes the footer; the BufWriter's into_inner flushes (and reports a failed
        // write); `finish` reports a failed flush behind; the file closes on drop.
        self.writer
            .take()
            .expect("not finished")
            .into_inner()
            .at(&self.tmp)?
            .into_inner()
            .map_err(|e| Error::new(&self.tmp, e.to_string()))?
            .finish()
            .at(&self.tmp)?;
        std::fs::rename(&self.tmp, &self.final_path).at(&self.final_path)?;
        // from here on the file is complete under its final name
        let bytes = std::fs::metadata(&self.final_path)
            .at(&self.final_path)?
            .len();
        Ok(Written {
            path: self.final_path.display().to_string(),
            rows: self.rows,
            bytes,
        })
    }
}

/// Write one table: in slices of 8,192 rows (zero-copy), as the writer's per-value level
/// buffers for a whole batch were 123 MB for 40,000 annotations' 384-d embeddings.
pub fn write_table(path: &Path, batch: RecordBatch) -> Result<Written> {
    const SLICE: usize = 8192;
    let mut w = TableWriter::create(path, batch.schema(), 1 << 20)?;
    let mut at = 0;
    while at < batch.num_rows() {
        let n = SLICE.min(batch.num_rows() - at);
        w.write(&batch.slice(at, n))?;
        at += n;
    }
    w.finish()
}

/// Frame rows of one split, buffered column-wise and flushed as batches into
/// `part-NNNNN.parquet` files of at most `rows_per_file` rows.
pub struct FramesWriter {
    dir: PathBuf,
    schema: SchemaRef,
    row_group_rows: usize,
    rows_per_file: u64,
    batch_rows: usize,
    split: String,
    scene: Vec<&'static str>,
    episode: Vec<i64>,
    frame: Vec<i64>,
    values: Vec<Vec<f64>>,
    current: Option<TableWriter>,
    part: usize,
    pub written: Vec<Written>,
}

impl FramesWriter {
    pub fn new(
        dir: &Path,
        split: &str,
        layout: FrameLayout,
        row_group_rows: usize,
        rows_per_file: u64,
    ) -> Result<Self> {
        crate::fsx::create_dir_all(dir)?;
        let schema = frames_schema(layout);
        let n = schema.fields().len() - 5;
        // Batches of 1,024 rows, a row group's worth appended to the writer in eight: the same
        // pages and bytes as one 8,192-row batch (the column writers cut pages every 1,024
        // values either way), in a third less memory (peak RSS 41 -> 27 MB at 20,000 frames).
        let batch_rows = row_group_rows.min(1024);
        Ok(FramesWriter {
            dir: dir.to_path_buf(),
            schema,
            row_group_rows,
            rows_per_file,
            batch_rows,
            split: split.to_string(),
            scene: Vec::with_capacity(batch_rows),
            episode: Vec::with_capacity(batch_rows),
            frame: Vec::with_capacity(batch_rows),
            // Not `vec![Vec::with_capacity(..); n]`: a clone of a Vec keeps none of its capacity.
            values: (0..n).map(|_| Vec::with_capacity(batch_rows)).collect(),
            current: None,
            part: 0,
            written: Vec::new(),
        })
    }

    /// Append rows of one episode, column by column (one pass per column instead of one push
    /// per value); `rows` are full feature rows, `obs` selects their columns ([`row_index`]).
    pub fn push_rows(
        &mut self,
        scene: Scene,
        episode: usize,
        frames: &[u64],
        rows: &[[f64; WIDTH]],
        obs: ObsSchema,
    ) -> Result<()> {
        let idx = row_index(obs);
        debug_assert_eq!(idx.len(), self.values.len());
        let mut done = 0;
        while done < rows.len() {
            let take = (self.batch_rows - self.frame.len()).min(rows.len() - done);
            let (fr, rw) = (&frames[done..done + take], &rows[done..done + take]);
            self.scene.extend(std::iter::repeat_n(scene.letter(), take));
            self.episode
                .extend(std::iter::repeat_n(episode as i64, take));
            self.frame.extend(fr.iter().map(|&f| f as i64));
            for (col, &j) in self.values.iter_mut().zip(&idx) {
                col.extend(rw.iter().map(|r| r[j]));
            }
            done += take;
            if self.frame.len() >= self.batch_rows {
                self.flush()?;
            }
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        let rows = self.frame.len();
        if rows == 0 {
            return Ok(());
        }
        // The next batch's buffers are sized up front: grown from empty they were reallocated
        // ~13 times a column a batch.
        let cap = self.batch_rows;
        let frame = std::mem::replace(&mut self.frame, Vec::with_capacity(cap));
        let timestamp: Vec<f64> = frame.iter().map(|&f| f as f64 / 30.0).collect();
        let mut cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(vec![self.split.as_str(); rows])),
            Arc::new(StringArray::from(std::mem::replace(
                &mut self.scene,
                Vec::with_capacity(cap),
            ))),
            Arc::new(Int64Array::from(std::mem::replace(
                &mut self.episode,
                Vec::with_capacity(cap),
            ))),
            Arc::new(Int64Array::from(frame)),
            Arc::new(Float64Array::from(timestamp)),
        ];
        for v in self.values.iter_mut() {
            cols.push(Arc::new(Float64Array::from(std::mem::replace(
                v,
                Vec::with_capacity(cap),
            ))));
        }
        let batch = RecordBatch::try_new(self.schema.clone(), cols)
            .map_err(|e| Error::msg(e.to_string()))?;
        if self.current.is_none() {
            let path = self.dir.join(format!("part-{:05}.parquet", self.part));
            self.current = Some(TableWriter::create(
                &path,
                self.schema.clone(),
                self.row_group_rows,
            )?);
        }
        let w = self.current.as_mut().unwrap();
        w.write(&batch)?;
        if w.rows >= self.rows_per_file {
            self.rotate()?;
        }
        Ok(())
    }

    fn rotate(&mut self) -> Result<()> {
        if let Some(w) = self.current.take() {
            self.written.push(w.finish()?);
            self.part += 1;
        }
        Ok(())
    }

    pub fn finish(mut self) -> Result<Vec<Written>> {
        self.flush()?;
        self.rotate()?;
        Ok(self.written)
    }
}

/// Positions in a full feature row of the value columns of `obs`, in column order.
pub fn row_index(obs: ObsSchema) -> Vec<usize> {
    let mut v: Vec<usize> = Vec::with_capacity(WIDTH);
    if obs.has_ro() {
        v.extend(0..15);
    }
    if obs.has_so() {
        v.extend(15..39);
    }
    v.extend(39..53);
    if obs.has_so() {
        v.extend(53..WIDTH);
    }
    v
}

pub fn episodes_batch(eps: &[&Episode]) -> Result<RecordBatch> {
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(
            eps.iter().map(|e| e.split.as_str()).collect::<Vec<_>>(),
        )),
        Arc::new(Int64Array::from(
            eps.iter().map(|e| e.index as i64).collect::<Vec<_>>(),
        )),
        Arc::new(StringArray::from(
            eps.iter().map(|e| e.scene.letter()).collect::<Vec<_>>(),
        )),
        Arc::new(Int64Array::from(
            eps.iter().map(|e| e.start as i64).collect::<Vec<_>>(),
        )),
        Arc::new(Int64Array::from(
            eps.iter().map(|e| e.end as i64).collect::<Vec<_>>(),
        )),
        Arc::new(Int64Array::from(
            eps.iter().map(|e| e.len() as i64).collect::<Vec<_>>(),
        )),
    ];
    RecordBatch::try_new(episodes_schema(), cols).map_err(|e| Error::msg(e.to_string()))
}

fn emb_array(rows: &[&[f32]], dim: i32) -> Result<ArrayRef> {
    let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
    let values = Arc::new(Float32Array::from(flat));
    let a = FixedSizeListArray::try_new(
        Arc::new(Field::new("item", DataType::Float32, false)),
        dim,
        values,
        None,
    )
    .map_err(|e| Error::msg(e.to_string()))?;
    Ok(Arc::new(a))
}

pub fn annotations_batch(anns: &[&Annotation]) -> Result<RecordBatch> {
    let dims: Vec<usize> = anns
        .iter()
        .filter_map(|a| a.embedding.as_ref().map(|e| e.len()))
        .collect();
    let dim = match (dims.first(), dims.len() == anns.len()) {
        (Some(&d), true) if dims.iter().all(|&x| x == d) => Some(d as i32),
        (None, _) => None,
        _ => {
            return Err(Error::msg(
                "annotations have embeddings of different widths (or some have none)",
            ))
        }
    };
    let s = |f: fn(&Annotation) -> &str| {
        Arc::new(StringArray::from(
            anns.iter().map(|a| f(a)).collect::<Vec<_>>(),
        )) as ArrayRef
    };
    let i = |f: fn(&Annotation) -> i64| {
        Arc::new(Int64Array::from(
            anns.iter().map(|a| f(a)).collect::<Vec<_>>(),
        )) as ArrayRef
    };
    let mut cols: Vec<ArrayRef> = vec![
        s(|a| &a.split),
        s(|a| &a.lang_folder),
        i(|a| a.index as i64),
        s(|a| &a.task),
        Arc::new(Int32Array::from(
            anns.iter()
                .map(|a| a.task_id.map(|t| t as i32))
                .collect::<Vec<_>>(),
        )),
        s(|a| &a.instruction),
        i(|a| a.start as i64),
        i(|a| a.end as i64),
        i(|a| a.start as i64),
        i(|a| a.end as i64 - 1),
        Arc::new(Int64Array::from(
            anns.iter()
                .map(|a| a.episode.map(|e| e as i64))
                .collect::<Vec<_>>(),
        )),
    ];
    if let Some(d) = dim {
        let rows: Vec<&[f32]> = anns
            .iter()
            .map(|a| a.embedding.as_deref().unwrap())
            .collect();
        cols.push(emb_array(&rows, d)?);
    }
    RecordBatch::try_new(annotations_schema(dim), cols).map_err(|e| Error::msg(e.to_string()))
}

pub fn task_embeddings_batch(
    folder: &str,
    dim: usize,
    rows: &[TaskEmbedding],
) -> Result<RecordBatch> {
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(vec![folder; rows.len()])),
        Arc::new(StringArray::from(
            rows.iter().map(|r| r.task.as_str()).collect::<Vec<_>>(),
        )),
        Arc::new(Int32Array::from(
            rows.iter()
                .map(|r| crate::model::task_id(&r.task).map(|t| t as i32))
                .collect::<Vec<_>>(),
        )),
        Arc::new(Int64Array::from(
            rows.iter().map(|r| r.index as i64).collect::<Vec<_>>(),
        )),
        Arc::new(StringArray::from(
            rows.iter()
                .map(|r| r.instruction.as_str())
                .collect::<Vec<_>>(),
        )),
        emb_array(
            &rows
                .iter()
                .map(|r| r.embedding.as_slice())
                .collect::<Vec<_>>(),
            dim as i32,
        )?,
    ];
    RecordBatch::try_new(task_embeddings_schema(dim as i32), cols)
        .map_err(|e| Error::msg(e.to_string()))
}

/// `--to parquet`: OUT/parquet/frames/split=<split>/part-NNNNN.parquet per split, then the
/// episodes, annotations and task-embeddings tables of the whole run.
pub struct ParquetSink {
    pub layout: FrameLayout,
    pub row_group_rows: usize,
    pub rows_per_file: u64,
    pub lang_folder: String,
}

impl super::Sink for ParquetSink {
    fn target(&self) -> &'static str {
        "parquet"
    }

    fn keys(&self) -> Vec<crate::source::calvin::npz::Key> {
        crate::source::calvin::npz::STATE.to_vec()
    }

    fn split(
        &mut self,
        feed: &dyn super::Feed,
        out: &super::output::Output,
    ) -> Result<Vec<Written>> {
        let s = feed.split();
        let n_frames: u64 = feed.pieces().iter().map(|p| p.last - p.first + 1).sum();
        let fdir = out
            .dir()
            .join("parquet")
            .join("frames")
            .join(format!("split={}", s.name));
        let mut w = FramesWriter::new(
            &fdir,
            &s.name,
            self.layout,
            self.row_group_rows,
            self.rows_per_file,
        )?;
        let pb = feed.bar(n_frames, "parquet");
        let obs = self.layout.obs;
        feed.rows(
            self.layout.order,
            self.layout.diff,
            &mut |ep, frames, rows| {
                let ids: Vec<u64> = frames.iter().map(|f| f.frame).collect();
                w.push_rows(ep.scene, ep.index, &ids, rows, obs)?;
                pb.inc(frames.len() as u64);
                Ok(())
            },
        )?;
        pb.finish_and_clear();
        let written = w.finish()?;
        // Their fsyncs run beside the rest of the run (the tables below, the next split).
        for f in &written {
            out.sync_soon(Path::new(&f.path));
        }
        Ok(written)
    }

    fn finish(
        &mut self,
        splits: &[&crate::source::Split],
        out: &super::output::Output,
    ) -> Result<Vec<Written>> {
        let dir = out.dir().join("parquet");
        crate::fsx::create_dir_all(&dir)?;
        let mut written = Vec::new();
        let eps: Vec<_> = splits.iter().flat_map(|s| s.episodes.iter()).collect();
        written.push(write_table(
            &dir.join("episodes.parquet"),
            episodes_batch(&eps)?,
        )?);
        let langs = || {
            splits
                .iter()
                .filter_map(|s| s.lang_folder(&self.lang_folder))
        };
        let anns: Vec<_> = langs().flat_map(|l| l.annotations.iter()).collect();
        written.push(write_table(
            &dir.join("annotations.parquet"),
            annotations_batch(&anns)?,
        )?);
        if let Some((dim, rows)) = langs().find_map(|l| l.task_embeddings.as_ref()) {
            let b = task_embeddings_batch(&self.lang_folder, *dim, rows)?;
            written.push(write_table(&dir.join("task_embeddings.parquet"), b)?);
        }
        Ok(written)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use parquet::file::reader::{FileReader, SerializedFileReader};

    /// `TableWriter` writes a row group at a time through `parquet`'s column writers, the last
    /// one in parallel: the file must be byte for byte what `ArrowWriter` writes from the same
    /// batches, with batches that straddle row groups, a last group part full, strings
    /// (dictionary), floats (BYTE_STREAM_SPLIT) and a fixed-size list.
    #[test]
    fn table_writer_writes_what_arrow_writer_writes() {
        let schema = Arc::new(Schema::new(vec![
            Field::new("scene", DataType::Utf8, false),
            Field::new("frame", DataType::Int64, false),
            Field::new("x", DataType::Float64, false),
            Field::new("emb", emb_type(3), false),
        ]));
        let batch = |from: i64, n: usize| {
            let f: Vec<i64> = (from..from + n as i64).collect();
            let emb: Vec<f32> = f
                .iter()
                .flat_map(|&i| [i as f32, 0.5, -(i as f32)])
                .collect();
            let item = Arc::new(Field::new("item", DataType::Float32, false));
            let cols: Vec<ArrayRef> = vec![
                Arc::new(StringArray::from(
                    f.iter()
                        .map(|i| ["A", "B", "C"][(i % 3) as usize])
                        .collect::<Vec<_>>(),
                )),
                Arc::new(Int64Array::from(f.clone())),
                Arc::new(Float64Array::from(
                    f.iter()
                        .map(|&i| (i as f64).sin() * 1e3)
                        .collect::<Vec<_>>(),
                )),
                Arc::new(FixedSizeListArray::new(
                    item,
                    3,
                    Arc::new(Float32Array::from(emb)),
                    None,
                )),
            ];
            RecordBatch::try_new(schema.clone(), cols).unwrap()
        };
        let sizes = [5usize, 3, 9, 1, 6, 2];
        let tmp = crate::testing::tempdir().unwrap();
        for rg in [7usize, 1, 8, 1 << 20] {
            let ours = tmp.path().join(format!("ours-{rg}.parquet"));
            let mut w = TableWriter::create(&ours, schema.clone(), rg).unwrap();
            let theirs = tmp.path().join(format!("theirs-{rg}.parquet"));
            let f = std::fs::File::create(&theirs).unwrap();
            let mut a = ArrowWriter::try_new(f, schema.clone(), Some(props(&schema, rg))).unwrap();
            let mut at = 0;
            for n in sizes {
                let b = batch(at, n);
                w.write(&b).unwrap();
                a.write(&b).unwrap();
                at += n as i64;
            }
            let written = w.finish().unwrap();
            a.close().unwrap();
            assert_eq!(written.rows, at as u64);
            let (x, y) = (
                std::fs::read(&ours).unwrap(),
                std::fs::read(&theirs).unwrap(),
            );
            assert!(
                x == y,
                "row groups of {rg}: {} vs {} bytes",
                x.len(),
                y.len()
            );
            let r = SerializedFileReader::new(std::fs::File::open(&ours).unwrap()).unwrap();
            assert_eq!(r.metadata().num_row_groups(), (at as usize).div_ceil(rg));
        }
    }
}
