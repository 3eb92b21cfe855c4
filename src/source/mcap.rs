//! Our MCAP read back: a `.mcap` file, or a folder holding them (e.g. `OUT/mcap/`), becomes the
//! same [`Dataset`] as the CALVIN npz it came from.
//!
//! Opening reads only each file's head (the `calvin.recording` and `calvin.annotations`
//! Metadata records and the attachments, written before the first chunk). Frames are streamed
//! from the four JointState topics with chunk and data-section CRCs checked; memory is bounded by
//! one chunk. Any robot log with these channels and records can stand in for CALVIN.

use std::collections::{BTreeMap, HashMap};
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

use super::{Dataset, FrameStore, LangFolder, Split, TaskEmbedding, SPLITS};
use crate::error::{Error, IoContext, Result};
use crate::model::{raw_scene_obs, task_id, Annotation, BlockOrder, Episode, Frame, Scene};
use crate::msg::{cdr, topics};
use crate::schema;

/// Largest record we accept: a lying length field must not become an allocation.
const RECORD_LIMIT: usize = 256 << 20;

/// A `.mcap` file, or a folder with `.mcap` files in it or in its subfolders (two levels).
pub fn is_mcap_input(path: &Path) -> bool {
    if path.is_file() {
        return path.extension().is_some_and(|e| e == "mcap");
    }
    !mcap_files(path).is_empty()
}

fn mcap_files(path: &Path) -> Vec<PathBuf> {
    fn walk(d: &Path, depth: usize, out: &mut Vec<PathBuf>) {
        let Ok(rd) = std::fs::read_dir(d) else { return };
        for e in rd.flatten() {
            let p = e.path();
            let hidden = e.file_name().to_string_lossy().starts_with('.');
            // file_type() comes with the directory listing: no stat per entry, which matters in
            // a CALVIN split of 500k npz files.
            let is_dir = e
                .file_type()
                .is_ok_and(|t| t.is_dir() || t.is_symlink() && p.is_dir());
            if is_dir && depth > 0 && !hidden {
                walk(&p, depth - 1, out);
            } else if p.extension().is_some_and(|x| x == "mcap") && !hidden {
                out.push(p);
            }
        }
    }
    let mut out = Vec::new();
    if path.is_file() {
        out.push(path.to_path_buf());
    } else {
        walk(path, 2, &mut out);
    }
    out.sort();
    out
}

/// Stream every record of a file to `f`; `f` returns false to stop early.
fn records(path: &Path, heads_only: bool, mut f: impl FnMut(Record) -> Result<bool>) -> Result<()> {
    let file = crate::fsx::open_input(path).at(path)?;
    let mut src = BufReader::with_capacity(1 << 20, file);
    let opts = LinearReaderOptions::default()
        .with_emit_chunks(heads_only)
        .with_validate_chunk_crcs(true)
        .with_validate_data_section_crc(!heads_only)
        .with_validate_summary_section_crc(!heads_only)
        .with_record_length_limit(RECORD_LIMIT);
    let mut r = LinearReader::new_with_options(opts);
    while let Some(ev) = r.next_event() {
        match ev.map_err(|e| Error::new(path, format!("MCAP: {e}")))? {
            LinearReadEvent::ReadRequest(n) => {
                let got = src.read(r.insert(n)).at(path)?;
                r.notify_read(got);
            }
            LinearReadEvent::Record { data, opcode } => {
                check_lengths(opcode, data)
                    .map_err(|e| Error::new(path, format!("MCAP record 0x{opcode:02x}: {e}")))?;
                let rec = mcap::parse_record(opcode, data)
                    .map_err(|e| Error::new(path, format!("MCAP record: {e}")))?;
                if !f(rec)? {
                    return Ok(());
                }
            }
        }
    }
    Ok(())
}

/// The `statistics.yaml` a split's MCAP carries as an attachment (the source's bytes, as they
/// were), from the first of its files that has one.
pub fn statistics_yaml(files: &[Vec<(u64, u64, PathBuf)>]) -> Result<Option<Vec<u8>>> {
    for (_, _, path) in files.iter().flatten() {
        let mut found = None;
        records(path, true, |rec| {
            Ok(match rec {
                Record::Attachment { header, data, .. }
                    if header.name == topics::ATT_STATISTICS =>
                {
                    found = Some(data.into_owned());
                    false
                }
                Record::Chunk { .. } | Record::Message { .. } | Record::DataEnd(_) => false,
                _ => true,
            })
        })?;
        if found.is_some() {
            return Ok(found);
        }
    }
    Ok(None)
}

/// Field layouts of the MCAP records (spec: mcap.dev/spec) as far as lengths go.
#[derive(Clone, Copy)]
enum F {
    /// fixed-size bytes
    Fixed(usize),
    /// u32 length + bytes (strings, schema data)
    Str,
    /// u32 byte length + Str key/value pairs
    StrMap,
    /// u32 byte length + fixed-size entries (u16->u64 maps, message index arrays)
    Blob32,
    /// u64 length + bytes (chunk records, attachment data)
    Blob64,
}

/// Every length field of a record fits in the record. `mcap::parse_record` reserves a string's
/// declared length before reading it (found by fuzzing: a 1.7 GB allocation from 200 bytes), so
/// this runs first: a lying length is an error, not an allocation.
fn check_lengths(op: u8, body: &[u8]) -> std::result::Result<(), String> {
    use F::*;
    let layout: &[F] = match op {
        0x01 => &[Str, Str],
        0x03 => &[Fixed(2), Str, Str, Str],
        0x04 => &[Fixed(4), Str, Str, StrMap],
        0x06 => &[Fixed(28), Str, Blob64],
        0x07 => &[Fixed(2), Blob32],
        0x08 => &[Fixed(32), Blob32, Fixed(8), Str, Fixed(16)],
        0x09 => &[Fixed(16), Str, Str, Blob64, Fixed(4)],
        0x0A => &[Fixed(40), Str, Str],
        0x0B => &[Fixed(42), Blob32],
        0x0C => &[Str, StrMap],
        0x0D => &[Fixed(16), Str],
        _ => return Ok(()),
    };
    let mut at = 0usize;
    let take = |at: &mut usize, n: u64, what: &str| -> std::result::Result<(), String> {
        let left = (body.len() - *at) as u64;
        if n > left {
            return Err(format!("{what} of {n} bytes in a record with {left} left"));
        }
        *at += n as usize;
        Ok(())
    };
    let u32_at = |at: usize| -> std::result::Result<u64, String> {
        body.get(at..at + 4)
            .map(|b| u32::from_le_bytes(b.try_into().unwrap()) as u64)
            .ok_or_else(|| "truncated length field".to_string())
    };
    for f in layout {
        match *f {
            Fixed(n) => take(&mut at, n as u64, "fixed fields")?,
            Str | Blob32 => {
                let n = u32_at(at)?;
                at += 4;
                take(&mut at, n, "a field")?;
            }
            StrMap => {
                let n = u32_at(at)?;
                at += 4;
                let end = at;
                take(&mut at, n, "a map")?;
                let mut k = end;
                while k < at {
                    let len = body
                        .get(k..k + 4)
                        .filter(|_| k + 4 <= at)
                        .map(|b| u32::from_le_bytes(b.try_into().unwrap()) as usize)
                        .ok_or("a map entry cut short")?;
                    k += 4;
                    if len > at - k {
                        return Err(format!(
                            "a map string of {len} bytes in a map with {} left",
                            at - k
                        ));
                    }
                    k += len;
                }
            }
            Blob64 => {
                let b = body.get(at..at + 8).ok_or("truncated length field")?;
                let n = u64::from_le_bytes(b.try_into().unwrap());
                at += 8;
                take(&mut at, n, "a field")?;
            }
        }
    }
    Ok(())
}

struct Head {
    recording: BTreeMap<String, String>,
    annotations: Vec<serde_json::Value>,
    statistics: bool,
    task_embeddings: Option<serde_json::Value>,
}

fn head(path: &Path) -> Result<Head> {
    let mut h = Head {
        recording: BTreeMap::new(),
        annotations: vec![],
        statistics: false,
        task_embeddings: None,
    };
    records(path, true, |rec| {
        Ok(match rec {
            Record::Metadata(m) if m.name == topics::META_RECORDING => {
                h.recording = m.metadata;
                true
            }
            Record::Metadata(m) if m.name == topics::META_ANNOTATIONS => {
                for v in m.metadata.values() {
                    h.annotations.push(serde_json::from_str(v).map_err(|e| {
                        Error::new(path, format!("{}: {e}", topics::META_ANNOTATIONS))
                    })?);
                }
                true
            }
            Record::Attachment { header, data, .. } => {
                if header.name == topics::ATT_STATISTICS {
                    h.statistics = true;
                } else if header.name == topics::ATT_TASK_EMBEDDINGS {
                    h.task_embeddings = Some(serde_json::from_slice(&data).map_err(|e| {
                        Error::new(path, format!("{}: {e}", topics::ATT_TASK_EMBEDDINGS))
                    })?);
                }
                true
            }
            Record::Chunk { .. } | Record::Message { .. } | Record::DataEnd(_) => false,
            _ => true,
        })
    })?;
    if h.recording.is_empty() {
        return Err(Error::new(
            path,
            format!(
                "no '{}' metadata record: not a calvin-tool recording",
                topics::META_RECORDING
            ),
        ));
    }
    Ok(h)
}

fn field<T: std::str::FromStr>(path: &Path, m: &BTreeMap<String, String>, key: &str) -> Result<T> {
    m.get(key).and_then(|v| v.parse().ok()).ok_or_else(|| {
        Error::new(
            path,
            format!("{}: missing or bad '{key}'", topics::META_RECORDING),
        )
    })
}

fn annotation(path: &Path, v: &serde_json::Value) -> Result<Annotation> {
    let bad = || {
        Error::new(
            path,
            format!("{}: malformed annotation {v}", topics::META_ANNOTATIONS),
        )
    };
    let s = |k: &str| v[k].as_str().map(String::from).ok_or_else(bad);
    let u = |k: &str| v[k].as_u64().ok_or_else(bad);
    let task = s("task")?;
    let embedding = match &v["embedding"] {
        serde_json::Value::Null => None,
        serde_json::Value::Array(a) => Some(
            a.iter()
                .map(|x| x.as_f64().map(|f| f as f32).ok_or_else(bad))
                .collect::<Result<Vec<f32>>>()?,
        ),
        _ => return Err(bad()),
    };
    Ok(Annotation {
        split: s("split")?,
        lang_folder: s("lang_folder")?,
        index: u("index")? as usize,
        task_id: task_id(&task),
        task,
        instruction: s("instruction")?,
        start: u("start")?,
        end: u("end")?,
        episode: None,
        embedding,
    })
}

/// Open every recording below `path` as a dataset.
pub fn open(path: &Path) -> Result<Dataset> {
    let files = mcap_files(path);
    if files.is_empty() {
        return Err(Error::new(path, "no .mcap files"));
    }
    let single = path.is_file();
    // (split) -> episode index -> (scene, first, last, slices)
    type Ep = (Scene, u64, u64, Vec<(u64, u64, PathBuf)>);
    let mut splits: BTreeMap<String, BTreeMap<usize, Ep>> = BTreeMap::new();
    let mut anns: BTreeMap<(String, String, usize), Annotation> = BTreeMap::new();
    let mut stats: HashMap<String, bool> = HashMap::new();
    let mut task_emb: HashMap<String, serde_json::Value> = HashMap::new();
    let mut problems: HashMap<String, Vec<Error>> = HashMap::new();
    for f in &files {
        let h = head(f)?;
        let m = &h.recording;
        let split: String = field(f, m, "split")?;
        let scene_s: String = field(f, m, "scene")?;
        let scene = Scene::from_calvin(&scene_s)
            .ok_or_else(|| Error::new(f, format!("unknown scene {scene_s:?}")))?;
        let (idx, e0, e1, s0, s1): (usize, u64, u64, u64, u64) = (
            field(f, m, "episode")?,
            field(f, m, "episode_first_frame")?,
            field(f, m, "episode_last_frame")?,
            field(f, m, "first_frame")?,
            field(f, m, "last_frame")?,
        );
        // One file given as DATASET is a dataset of what it holds: its recording (or slice of
        // one) is that dataset's episode 0, wherever it sat in the split it was written from.
        let (idx, e0, e1) = if single { (0, s0, s1) } else { (idx, e0, e1) };
        let ep = splits
            .entry(split.clone())
            .or_default()
            .entry(idx)
            .or_insert((scene, e0, e1, vec![]));
        if (ep.0, ep.1, ep.2) != (scene, e0, e1) {
            problems.entry(split.clone()).or_default().push(Error::new(
                f,
                format!("episode {idx} described differently by another file"),
            ));
        }
        ep.3.push((s0, s1, f.clone()));
        for a in &h.annotations {
            let a = annotation(f, a)?;
            anns.insert((a.split.clone(), a.lang_folder.clone(), a.index), a);
        }
        *stats.entry(split.clone()).or_default() |= h.statistics;
        if let Some(t) = h.task_embeddings {
            task_emb.insert(split.clone(), t);
        }
    }

    let mut out = Vec::new();
    let mut names: Vec<&String> = splits.keys().collect();
    names.sort_by_key(|n| {
        (
            SPLITS.iter().position(|s| s == n).unwrap_or(9),
            n.to_string(),
        )
    });
    for name in names {
        let eps = &splits[name];
        let mut split_problems = problems.remove(name).unwrap_or_default();
        let mut episodes = Vec::new();
        let mut store = Vec::new();
        // No npz files behind an MCAP source: nothing is missing, nothing stray. (Never built
        // from the ranges: a lying `episode_last_frame` must not become an allocation.)
        let frame_files = Vec::new();
        for (i, (idx, (scene, e0, e1, slices))) in eps.iter().enumerate() {
            let mut slices = slices.clone();
            slices.sort();
            // slices must tile the episode exactly
            let mut next = *e0;
            for (a, b, p) in &slices {
                if *a != next || b < a {
                    split_problems.push(Error::new(
                        p,
                        format!("slice [{a}, {b}] does not continue episode {idx} at frame {next}"),
                    ));
                }
                next = b.saturating_add(1);
            }
            if e1 < e0 || next != e1.saturating_add(1) {
                split_problems.push(Error::new(
                    path,
                    format!(
                        "episode {idx} [{e0}, {e1}] ends at {} in the files",
                        next.saturating_sub(1)
                    ),
                ));
            }
            if i != *idx {
                split_problems.push(Error::new(
                    path,
                    format!("{name}: episode {i} has no file (found {idx})"),
                ));
            }
            episodes.push(Episode {
                split: name.clone(),
                index: *idx,
                scene: *scene,
                start: *e0,
                end: *e1,
            });
            store.push(slices);
        }
        let mut lang: BTreeMap<String, Vec<Annotation>> = BTreeMap::new();
        for ((s, folder, _), a) in &anns {
            if s == name {
                let mut a = a.clone();
                a.episode = episodes
                    .iter()
                    .find(|e| e.start <= a.start && a.end >= 1 && a.end - 1 <= e.end)
                    .map(|e| e.index);
                lang.entry(folder.clone()).or_default().push(a);
            }
        }
        let te = task_emb
            .get(name)
            .map(|t| task_embeddings(path, t))
            .transpose()?;
        let mut lang: Vec<LangFolder> = lang
            .into_iter()
            .map(|(n, annotations)| {
                let emb_dim = annotations
                    .first()
                    .and_then(|a| a.embedding.as_ref().map(|e| e.len()));
                let task_embeddings = te
                    .as_ref()
                    .filter(|(folder, _)| *folder == n)
                    .map(|(_, t)| t.clone());
                LangFolder {
                    name: n,
                    annotations,
                    emb_dim,
                    task_embeddings,
                }
            })
            .collect();
        if lang.is_empty() {
            if let Some((folder, t)) = te {
                lang.push(LangFolder {
                    name: folder,
                    annotations: vec![],
                    emb_dim: None,
                    task_embeddings: Some(t),
                });
            }
        }
        out.push(Split {
            name: name.clone(),
            dir: path.to_path_buf(),
            rows: episodes.iter().map(|e| (e.start, e.end)).collect(),
            episodes,
            ep_lens: None,
            scene_info: None,
            lang,
            has_statistics: stats.get(name).copied().unwrap_or(false),
            frame_files,
            problems: split_problems,
            missing: Vec::new(),
            warnings: Vec::new(),
            notes: vec![],
            incomplete: vec![],
            tree: Default::default(),
            store: FrameStore::Mcap(store),
        });
    }
    Ok(Dataset {
        root: path.to_path_buf(),
        splits: out,
    })
}

type TaskEmb = (String, (usize, Vec<TaskEmbedding>));

fn task_embeddings(path: &Path, v: &serde_json::Value) -> Result<TaskEmb> {
    let bad = || Error::new(path, format!("{}: malformed", topics::ATT_TASK_EMBEDDINGS));
    let folder = v["lang_folder"].as_str().ok_or_else(bad)?.to_string();
    let dim = v["embedding_dim"].as_u64().ok_or_else(bad)? as usize;
    let rows = v["rows"]
        .as_array()
        .ok_or_else(bad)?
        .iter()
        .map(|r| {
            Ok(TaskEmbedding {
                task: r["task"].as_str().ok_or_else(bad)?.to_string(),
                index: r["index"].as_u64().ok_or_else(bad)? as usize,
                instruction: r["instruction"].as_str().ok_or_else(bad)?.to_string(),
                embedding: r["embedding"]
                    .as_array()
                    .ok_or_else(bad)?
                    .iter()
                    .map(|x| x.as_f64().map(|f| f as f32).ok_or_else(bad))
                    .collect::<Result<_>>()?,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    Ok((folder, (dim, rows)))
}

/// The frames `[first, last]` of one file, in order, with `scene_obs` back in CALVIN's slots.
pub fn read_frames(path: &Path, scene: Scene, first: u64, last: u64) -> Result<Vec<Frame>> {
    // Every frame costs bytes in the file: a lying range in the metadata cannot allocate more.
    let len = std::fs::metadata(path).at(path)?.len();
    if last < first || last - first >= len {
        return Err(Error::new(
            path,
            format!("frame range [{first}, {last}] does not fit a file of {len} bytes"),
        ));
    }
    let n = (last - first + 1) as usize;
    let mut frames: Vec<Option<Frame>> = vec![None; n];
    let mut parts = vec![0u8; n];
    let mut channels: HashMap<u16, u8> = HashMap::new();
    let ro: Vec<String> = schema::ro().into_iter().map(|f| f.name).collect();
    let act: Vec<String> = schema::action().into_iter().map(|f| f.name).collect();
    let rel: Vec<String> = schema::rel_action().into_iter().map(|f| f.name).collect();
    let so_colour: Vec<String> = schema::so(BlockOrder::Colour)
        .into_iter()
        .map(|f| f.name)
        .collect();
    let so_raw: Vec<String> = schema::so(BlockOrder::Raw)
        .into_iter()
        .map(|f| f.name)
        .collect();
    records(path, false, |rec| {
        match rec {
            Record::Channel(c) => {
                let k = match c.topic.as_str() {
                    topics::ROBOT_OBS => 1,
                    topics::SCENE_OBS => 2,
                    topics::ACTIONS => 4,
                    topics::REL_ACTIONS => 8,
                    _ => 0,
                };
                if k != 0 {
                    channels.insert(c.id, k);
                }
            }
            Record::Message { header, data } => {
                let Some(&k) = channels.get(&header.channel_id) else {
                    return Ok(true);
                };
                let frame = header.sequence as u64;
                if frame < first || frame > last {
                    return Err(Error::new(
                        path,
                        format!("message for frame {frame} outside the file's [{first}, {last}]"),
                    ));
                }
                let (names, values) = cdr::read_joint_state(&data).map_err(|e| e.in_file(path))?;
                let slot = frame as usize - first as usize;
                let f = frames[slot].get_or_insert(Frame {
                    frame,
                    robot_obs: [0.0; 15],
                    scene_obs: [0.0; 24],
                    actions: [0.0; 7],
                    rel_actions: [0.0; 7],
                });
                let check = |want: &[String]| -> Result<()> {
                    if names != want || values.len() != want.len() {
                        return Err(Error::new(
                            path,
                            format!("frame {frame}: fields {names:?}, expected {want:?}"),
                        ));
                    }
                    Ok(())
                };
                match k {
                    1 => {
                        check(&ro)?;
                        f.robot_obs.copy_from_slice(&values);
                    }
                    2 => {
                        let so: [f64; 24] = values
                            .as_slice()
                            .try_into()
                            .map_err(|_| Error::new(path, "scene_obs: not 24 values"))?;
                        if names == so_raw {
                            f.scene_obs = so;
                        } else {
                            check(&so_colour)?;
                            f.scene_obs = raw_scene_obs(&so, scene, BlockOrder::Colour);
                        }
                    }
                    4 => {
                        check(&act)?;
                        f.actions.copy_from_slice(&values);
                    }
                    _ => {
                        check(&rel)?;
                        f.rel_actions.copy_from_slice(&values);
                    }
                }
                parts[slot] |= k;
            }
            _ => {}
        }
        Ok(true)
    })?;
    frames
        .into_iter()
        .zip(parts)
        .enumerate()
        .map(|(i, (f, p))| match (f, p) {
            (Some(f), 15) => Ok(f),
            _ => Err(Error::new(
                path,
                format!(
                    "frame {} lacks some of robot_obs, scene_obs, actions, rel_actions",
                    first + i as u64
                ),
            )),
        })
        .collect()
}
