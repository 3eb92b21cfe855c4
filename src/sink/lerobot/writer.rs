//! The split writer: plans the episodes, then writes data, videos and the episode table in order.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{ArrayRef, Float32Array, Int64Array, RecordBatch};
use arrow::datatypes::SchemaRef;
use serde_json::{json, Value};

use crate::error::{Error, Result};
use crate::sink::{write_json, Written};
use crate::source::{FrameStore, Split};
use episodes::Plan;

use super::*;

/// The split's LeRobot episodes, refusing videos from a source without camera frames and
/// warning about recordings the annotations layout leaves out.
pub(super) fn plan_split(s: &Split, o: &Options, warn: &dyn Fn(String)) -> Result<Plan> {
    if o.video.is_some() && !matches!(s.store, FrameStore::Npz(_)) {
        return Err(Error::new(
            &s.dir,
            "LeRobot videos are made from CALVIN's npz camera frames, which this source does not \
             hold: convert the npz folder, or pass --images none for a state-only dataset",
        ));
    }
    let plan = episodes::plan(s, &o.lang_folder, o.layout, o.task_text)?;
    if !plan.unannotated.is_empty() {
        let frames: u64 = plan.unannotated.iter().map(|&i| s.episodes[i].len()).sum();
        warn(format!(
            "{}: {} of {} recordings ({frames} frames) have no language annotation and are left \
             out of the annotations layout (--lerobot-episodes recordings keeps every frame)",
            s.name,
            plan.unannotated.len(),
            s.episodes.len()
        ));
    }
    Ok(plan)
}

/// The skeleton of every episode's row (no statistics, no videos): what the annotations table
/// needs of the episodes, the same in every shard.
pub(super) fn skeleton_rows(s: &Split, plan: &Plan) -> Vec<EpisodeRow> {
    let mut from = 0;
    plan.episodes
        .iter()
        .map(|ep| {
            let r = EpisodeRow {
                length: ep.len(),
                tasks: Vec::new(),
                data: At::default(),
                from,
                videos: Vec::new(),
                recording: ep.recording,
                scene: s.episodes[ep.recording].scene.letter(),
                first_frame: ep.first,
                last_frame: ep.last,
                annotation: ep.annotation,
                stats: Vec::new(),
            };
            from += ep.len();
            r
        })
        .collect()
}

/// One split's dataset as it is written: the data and video files, the episodes so far, and
/// the statistics of the current episode and of the whole split.
pub(super) struct SplitWriter<'a> {
    pub(super) s: &'a Split,
    pub(super) o: &'a Options,
    pub(super) plan: &'a Plan,
    pub(super) root: PathBuf,
    pub(super) meta: PathBuf,
    pub(super) feats: Vec<Feature>,
    pub(super) schema: SchemaRef,
    pub(super) data: DataFiles,
    /// A single run's video files per camera (a shard keeps its segments for the merge).
    pub(super) placers: Vec<segments::Placer>,
    pub(super) sharded: bool,
    /// The plan index of `rows[0]`.
    pub(super) first_episode: usize,
    pub(super) rows: Vec<EpisodeRow>,
    /// Rows whose statistics are done.
    pub(super) ended: usize,
    /// The dataset's frame index of the next frame.
    pub(super) index: u64,
    /// The current episode's stored values per non-video column, in row order; at its end
    /// they become its statistics and join `totals`.
    pub(super) values: Vec<Vec<f64>>,
    pub(super) totals: Totals,
    /// The current episode's pixel histograms per camera, and the dataset's.
    pub(super) hist: Vec<stats::Image>,
    pub(super) all_images: Vec<stats::Image>,
    pub(super) table: tables::Table,
    /// Per camera, the shard's segments as encoded (index, frames, bytes).
    pub(super) segs: Vec<(usize, u64, Vec<u64>)>,
}

impl<'a> SplitWriter<'a> {
    #[allow(clippy::too_many_arguments)]
    pub(super) fn open(
        s: &'a Split,
        o: &'a Options,
        root: &Path,
        plan: &'a Plan,
        lengths: &[u64],
        first_episode: usize,
        sharded: bool,
    ) -> SplitWriter<'a> {
        let feats = features(o);
        let schema = data_schema(&feats);
        // Uncompressed bytes of a data row: 4 per float32, 8 per int64.
        let row_bytes: u64 = feats
            .iter()
            .map(|f| match f.kind {
                Kind::Vector(n) => 4 * n as u64,
                Kind::Float => 4,
                Kind::Int => 8,
                Kind::Video(_) => 0,
            })
            .sum();
        let max_rows = ((mib(o.data_files_size_in_mb) / row_bytes as f64) as u64).max(1);
        let data = DataFiles {
            base: root.join("data"),
            schema: schema.clone(),
            at: match o.version {
                Version::V30 => data_files_of(lengths, max_rows, o.chunks_size),
                Version::V21 => (0..lengths.len() as u64)
                    .map(|e| At {
                        chunk: e / o.chunks_size,
                        file: e,
                    })
                    .collect(),
            },
            v21: (o.version == Version::V21).then_some(o.chunks_size),
            open: None,
            written: Vec::new(),
        };
        let placers = match (&o.video, sharded) {
            (Some(_), false) => cameras(o.depth)
                .iter()
                .map(|(name, _)| {
                    segments::Placer::new(
                        root,
                        name,
                        o.version,
                        mib(o.video_files_size_in_mb),
                        o.chunks_size,
                        true,
                    )
                })
                .collect(),
            _ => Vec::new(),
        };
        let meta = root.join("meta");
        let ncols = feats.iter().map(width).sum();
        let ncams = if o.video.is_some() {
            cameras(o.depth).len()
        } else {
            0
        };
        SplitWriter {
            s,
            o,
            plan,
            root: root.to_path_buf(),
            table: match o.version {
                Version::V30 => tables::Table::V30(Box::new(tables::EpisodesTable::new(
                    &meta.join("episodes"),
                    &feats,
                    o,
                    first_episode,
                ))),
                Version::V21 => {
                    tables::Table::V21(tables::EpisodesJsonl::new(&meta, first_episode))
                }
            },
            meta,
            values: vec![Vec::new(); ncols],
            totals: Totals::new(&feats),
            hist: vec![stats::Image::default(); ncams],
            all_images: vec![stats::Image::default(); ncams],
            rows: Vec::new(),
            ended: 0,
            index: lengths[..first_episode].iter().sum(),
            first_episode,
            feats,
            schema,
            data,
            placers,
            sharded,
            segs: Vec::new(),
        }
    }

    /// Where segments are encoded: a shard's own folder, or a hidden one a single run empties.
    pub(super) fn segment_dirs(&self) -> Vec<PathBuf> {
        let base = if self.sharded {
            self.root.join(SEGMENTS)
        } else {
            self.root.join(".segments")
        };
        cameras(self.o.depth)
            .iter()
            .map(|(name, _)| base.join(name))
            .collect()
    }

    /// A finished segment: placed in its video files (a single run) and its episodes written.
    pub(super) fn segment(&mut self, seg: Segment, progress: &dyn Fn(u64)) -> Result<()> {
        let mut placed = Vec::new();
        for (cam, file) in seg.files.iter().enumerate() {
            placed.push(match self.placers.get_mut(cam) {
                Some(p) => p.add(file)?,
                // a shard: the segment itself stands for its file, merge places it
                None => (
                    At {
                        chunk: 0,
                        file: seg.index as u64,
                    },
                    0,
                ),
            });
        }
        if self.sharded {
            self.segs.push((
                seg.index,
                seg.files.first().map_or(0, |f| f.frames),
                seg.files.iter().map(|f| f.bytes).collect(),
            ));
        }
        let mut within = 0u64;
        for (k, ep) in seg.episodes.into_iter().enumerate() {
            let e = seg.first + k;
            let vids = placed
                .iter()
                .map(|&(at, before)| (at, (before + within) as f64 / FPS as f64))
                .collect();
            self.start_episode(e, vids)?;
            for c in ep.frames.chunks((READ_CHUNK * 4) as usize) {
                self.write_data(&Chunk {
                    episode: e,
                    frames: c.to_vec(),
                })?;
            }
            self.hist = ep.hist;
            progress(ep.frames.len() as u64);
            within += self.plan.episodes[e].len();
            self.end_episode()?;
        }
        Ok(())
    }

    /// Episode `e` of the plan begins: its place in the data and video files.
    pub(super) fn start_episode(&mut self, e: usize, videos: Vec<(At, f64)>) -> Result<()> {
        let ep = &self.plan.episodes[e];
        let rec = &self.s.episodes[ep.recording];
        let at = self.data.start_episode(e)?;
        self.rows.push(EpisodeRow {
            length: ep.len(),
            tasks: ep
                .tasks()
                .iter()
                .map(|&t| self.plan.tasks[t as usize].clone())
                .collect(),
            data: at,
            from: self.index,
            videos,
            recording: ep.recording,
            scene: rec.scene.letter(),
            first_frame: ep.first,
            last_frame: ep.last,
            annotation: ep.annotation,
            stats: Vec::new(),
        });
        Ok(())
    }

    /// The last episode of `rows` is complete: its statistics, then the episodes table.
    pub(super) fn end_episode(&mut self) -> Result<()> {
        if self.ended == self.rows.len() {
            return Ok(());
        }
        self.ended = self.rows.len();
        if let Some(r) = self.rows.last_mut() {
            r.stats = self
                .totals
                .episode(&self.feats, &mut self.values, &self.hist);
            for (a, b) in self.all_images.iter_mut().zip(self.hist.iter()) {
                a.absorb(b);
            }
            self.hist
                .iter_mut()
                .for_each(|h| *h = stats::Image::default());
            self.table.add(&self.feats, &mut self.rows, self.o)?;
        }
        Ok(())
    }

    /// A chunk's data rows, and its values for the episode's statistics.
    pub(super) fn write_data(&mut self, c: &Chunk) -> Result<()> {
        let ep = &self.plan.episodes[c.episode];
        let rec = &self.s.episodes[ep.recording];
        let n = c.frames.len();
        let mut cols: [Vec<f32>; 3] = Default::default();
        let mut ints: [Vec<i64>; 5] = Default::default();
        let mut ts = Vec::with_capacity(n);
        for fr in &c.frames {
            let fi = fr.frame - ep.first;
            let task = ep.task_at(fi);
            let vals = frame_values(self.o, fr, rec.scene);
            let t = (fi as f64 / FPS as f64) as f32;
            ts.push(t);
            let iv = [
                fi as i64,
                c.episode as i64,
                self.index as i64,
                task as i64,
                fr.frame as i64,
            ];
            // The value columns in feature order: 3 vectors, timestamp, the 5 ints.
            let mut k = self.values.iter_mut();
            for (col, v) in cols.iter_mut().zip(&vals) {
                col.extend_from_slice(v);
                for (&y, dst) in v.iter().zip(&mut k) {
                    dst.push(y as f64);
                }
            }
            k.next().expect("timestamp").push(t as f64);
            for ((col, &v), dst) in ints.iter_mut().zip(&iv).zip(k) {
                col.push(v);
                dst.push(v as f64);
            }
            self.index += 1;
        }
        let mut arrays: Vec<ArrayRef> = Vec::with_capacity(self.schema.fields().len());
        for (col, w) in cols.into_iter().zip([15, 24, 7]) {
            arrays.push(fixed_list(col, w));
        }
        arrays.push(Arc::new(Float32Array::from(ts)));
        for col in ints {
            arrays.push(Arc::new(Int64Array::from(col)));
        }
        let batch = RecordBatch::try_new(self.schema.clone(), arrays)
            .map_err(|e| Error::msg(format!("internal error: data batch: {e}")))?;
        self.data.writer().write(&batch)
    }

    /// Close the data and video files, then the meta folder: episodes, tasks, annotations,
    /// and a single run's stats.json and info.json, or a shard's record for the merge.
    pub(super) fn finish(mut self, units: &[(usize, usize)]) -> Result<Vec<Written>> {
        drop(std::mem::take(&mut self.values));
        let (s, o, meta) = (self.s, self.o, self.meta.clone());
        let mut written = self.data.finish()?;
        let mut video_info = Vec::new();
        for (c, (p, (_, key))) in self.placers.iter_mut().zip(cameras(o.depth)).enumerate() {
            p.close()?;
            written.extend(p.written.iter().cloned());
            let vo = o.video.as_ref().expect("videos");
            let (w, h) = (key.shape[1] as u32, key.shape[0] as u32);
            video_info.push(match p.first_file() {
                Some(f) => video::probe(&f, vo, w, h, FPS, is_depth(c)),
                None => Value::Null,
            });
        }
        if !self.sharded && o.video.is_some() {
            let _ = std::fs::remove_dir_all(self.root.join(".segments"));
        }
        written.extend(self.table.finish(&self.feats, &mut self.rows, o)?);
        crate::fsx::create_dir_all(&meta)?;
        written.push(match o.version {
            Version::V30 => tables::write_tasks(&meta.join("tasks.parquet"), &self.plan.tasks)?,
            Version::V21 => tables::write_tasks_jsonl(&meta.join("tasks.jsonl"), &self.plan.tasks)?,
        });
        written.push(tables::write_annotations(
            &meta.join("calvin_annotations.parquet"),
            s,
            self.plan,
            &skeleton_rows(s, self.plan),
        )?);
        let episodes = self.plan.episodes.len();
        let frames: u64 = self.plan.episodes.iter().map(|e| e.len()).sum();
        let mut json_files = vec!["calvin.json"];
        if self.sharded {
            // The merge probes the files it makes for each camera's codec.
            let vi = vec![Value::Null; self.hist.len()];
            let info = info_json(s, o, &self.feats, &vi, episodes, frames, self.plan);
            let (cols, runs) = self.totals.shard_record();
            let mut npy = crate::sink::npy::NpyWriter::create(
                &meta.join(SHARD_VALUES),
                "<f8",
                &[runs.len() as u64, 2],
            )?;
            for (v, c) in runs {
                npy.push_f64(&[v, c as f64])?;
            }
            written.push(npy.finish()?);
            let rec = json!({
                "episodes": [self.first_episode, self.first_episode + self.rows.len()],
                "total_episodes": episodes,
                "total_frames": frames,
                "units": [units.first().map_or(0, |u| u.0), units.last().map_or(0, |u| u.1)],
                "segments": self.segs.iter().map(|(i, f, b)| json!({"index": i, "frames": f, "bytes": b})).collect::<Vec<_>>(),
                "action": o.action,
                "version": o.version,
                "video": o.video.is_some(),
                "depth": o.depth,
                "chunks_size": o.chunks_size,
                "video_files_size_in_mb": o.video_files_size_in_mb,
                "info": info,
                "columns": cols,
                "images": self.all_images.iter().map(|i| json!({
                    "frames": i.frames,
                    "hist": i.hist.iter().map(|h| h.to_vec()).collect::<Vec<_>>(),
                    "depth": i.depth.as_ref().map(|d| json!({"partial": d.partial.to_json(), "codes": d.codes})),
                })).collect::<Vec<_>>(),
            });
            write_json(&meta.join(SHARD_JSON), &rec)?;
            json_files.push(SHARD_JSON);
        } else {
            let total = self.totals.finish(&self.feats, &self.all_images);
            write_json(&meta.join("stats.json"), &stats_json(&self.feats, &total))?;
            let info = info_json(s, o, &self.feats, &video_info, episodes, frames, self.plan);
            write_json(&meta.join("info.json"), &info)?;
            json_files.extend(["stats.json", "info.json"]);
        }
        write_json(&meta.join("calvin.json"), &calvin_json(s, o, self.plan))?;
        for f in json_files {
            written.push(Written::of(&meta.join(f), 0)?);
        }
        // a shard's segments, for its manifest (merge checks them like every file)
        let segs = self.root.join(SEGMENTS);
        if self.sharded && segs.is_dir() {
            for f in crate::sink::output::files_below(&segs, &segs)? {
                written.push(Written::of(&segs.join(f), 0)?);
            }
        }
        Ok(written)
    }
}
