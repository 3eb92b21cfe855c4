//! A CALVIN dataset on disk: a root with `training/` and `validation/` (task_D_D, task_ABC_D,
//! task_ABCD_D, calvin_debug_dataset), or one such folder on its own.
//!
//! Frames belong to episodes from `ep_start_end_ids.npy`, never to a glob: folders have gaps
//! and stray frames. Side-file problems that leave the data usable (a scene not covered, an
//! annotation outside its episode) are collected in [`Split::problems`] so that `validate` can
//! report all of them.

pub mod archive;
pub mod npy;
pub mod npz;
pub mod pickle;
pub mod side;

use std::path::Path;

use super::{Dataset, FrameStore, LangFolder, Split, DEFAULT_LANG, SPLITS};
use crate::error::{Error, IoContext, Result};
use crate::model::{task_id, Annotation, Episode, Scene};

/// Open a CALVIN root or split folder.
pub fn open(path: &Path) -> Result<Dataset> {
    if !path.is_dir() {
        return Err(Error::new(
            path,
            "not a folder (expected a CALVIN dataset root or split folder)",
        ));
    }
    let mut splits = Vec::new();
    if path.join("ep_start_end_ids.npy").is_file() {
        let name = match path.file_name().and_then(|n| n.to_str()) {
            Some(n @ ("training" | "validation")) => n.to_string(),
            _ => "training".to_string(),
        };
        splits.push(open_split(path, &name)?);
    } else {
        for name in SPLITS {
            let dir = path.join(name);
            if dir.join("ep_start_end_ids.npy").is_file() {
                splits.push(open_split(&dir, name)?);
            } else if dir.is_dir() {
                return Err(Error::new(dir.join("ep_start_end_ids.npy"), "missing"));
            }
        }
    }
    if splits.is_empty() {
        return Err(Error::new(
            path,
            "no CALVIN split here: expected training/ and/or validation/ with ep_start_end_ids.npy",
        ));
    }
    Ok(Dataset {
        root: path.to_path_buf(),
        splits,
    })
}

fn open_split(dir: &Path, name: &str) -> Result<Split> {
    let ids_path = dir.join("ep_start_end_ids.npy");
    let rows = side::ep_start_end_ids(&ids_path)?;
    let mut problems = Vec::new();
    let mut notes = Vec::new();

    let lens_path = dir.join("ep_lens.npy");
    let ep_lens = if lens_path.is_file() {
        match side::ep_lens(&lens_path) {
            Ok(l) => {
                let computed: Vec<i64> = rows.iter().map(|&(s, e)| (e - s + 1) as i64).collect();
                if l != computed {
                    notes.push(format!(
                        "{}: {:?} differs from the lengths of ep_start_end_ids.npy {:?}; lengths are taken from ep_start_end_ids.npy",
                        lens_path.display(),
                        l,
                        computed
                    ));
                }
                Some(l)
            }
            Err(e) => {
                problems.push(e);
                None
            }
        }
    } else {
        None
    };

    let si_path = dir.join("scene_info.npy");
    let scene_info = if si_path.is_file() {
        Some(side::scene_info(&si_path)?)
    } else {
        None
    };

    // Episodes sorted by start, each with its scene.
    let mut sorted = rows.clone();
    sorted.sort_unstable();
    let mut episodes = Vec::with_capacity(sorted.len());
    for (i, &(start, end)) in sorted.iter().enumerate() {
        if i > 0 && start <= sorted[i - 1].1 {
            problems.push(Error::new(
                &ids_path,
                format!(
                    "episodes [{}, {}] and [{start}, {end}] overlap",
                    sorted[i - 1].0,
                    sorted[i - 1].1
                ),
            ));
            continue;
        }
        let scene = match &scene_info {
            Some(si) => {
                let hit = si.iter().find(|&&(_, a, b)| a <= start && start <= b);
                match hit {
                    Some(&(sc, _, b)) if end <= b => Some(sc),
                    Some(&(sc, _, b)) => {
                        problems.push(Error::new(
                            &si_path,
                            format!(
                                "episode [{start}, {end}] crosses the end of scene {} at {b}",
                                sc.letter()
                            ),
                        ));
                        None
                    }
                    None if name == "validation" => Some(Scene::D),
                    None => {
                        problems.push(Error::new(
                            &si_path,
                            format!("no scene covers episode [{start}, {end}]"),
                        ));
                        None
                    }
                }
            }
            // CALVIN's validation folders are scene D and ship no scene_info.npy.
            None if name == "validation" => Some(Scene::D),
            None => {
                problems.push(Error::new(
                    &si_path,
                    format!("missing: the scene of training episode [{start}, {end}] is unknown"),
                ));
                None
            }
        };
        if let Some(scene) = scene {
            episodes.push(Episode {
                split: name.to_string(),
                index: episodes.len(),
                scene,
                start,
                end,
            });
        }
    }

    // One listing of the folder (500k entries in CALVIN): frame files and language folders.
    let mut frame_files = Vec::new();
    let mut lang_names = Vec::new();
    for entry in std::fs::read_dir(dir).at(dir)? {
        let entry = entry.at(dir)?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if let Some(id) = npz::frame_id(name) {
            frame_files.push(id);
        } else if name.starts_with("lang_") && entry.path().join("auto_lang_ann.npy").is_file() {
            lang_names.push(name.to_string());
        }
    }
    frame_files.sort_unstable();
    let missing = missing_ranges(&episodes, &frame_files);

    // statistics.yaml: checked (validate reports a bad one), never needed to convert.
    let stats_path = dir.join("statistics.yaml");
    let mut warnings = Vec::new();
    if stats_path.is_file() {
        let r = match std::fs::metadata(&stats_path) {
            Ok(m) if m.len() > 64 << 20 => Err(format!("{} bytes: not a statistics file", m.len())),
            _ => crate::fsx::read_input(&stats_path)
                .map_err(|e| e.to_string())
                .and_then(|b| side::statistics_yaml(&b)),
        };
        if let Err(e) = r {
            warnings.push(Error::new(
                &stats_path,
                format!("not CALVIN's statistics structure: {e}; copied into the MCAP as it is"),
            ));
        }
    }

    let mut split = Split {
        name: name.to_string(),
        dir: dir.to_path_buf(),
        rows,
        episodes,
        ep_lens,
        scene_info,
        lang: Vec::new(),
        has_statistics: dir.join("statistics.yaml").is_file(),
        frame_files,
        problems,
        missing,
        warnings,
        notes,
        store: FrameStore::Npz(dir.to_path_buf()),
    };
    split.lang = lang_folders(&mut split, lang_names)?;
    Ok(split)
}

/// Frame ids inside `episodes` (sorted, disjoint) that have no file, as inclusive ranges. Walks
/// the files present, never the ids a range claims: an episode ending at 2^63 costs nothing.
fn missing_ranges(episodes: &[Episode], files: &[u64]) -> Vec<(u64, u64)> {
    let mut out = Vec::new();
    for ep in episodes {
        let lo = files.partition_point(|&f| f < ep.start);
        let hi = files.partition_point(|&f| f <= ep.end);
        let mut next = ep.start; // first id not yet accounted for
        for &f in &files[lo..hi] {
            if f > next {
                out.push((next, f - 1));
            }
            next = f + 1;
        }
        if next <= ep.end {
            out.push((next, ep.end));
        }
    }
    out
}

/// `lang_annotations/` first, then every `lang_<model>/` in name order.
fn lang_folders(split: &mut Split, mut names: Vec<String>) -> Result<Vec<LangFolder>> {
    names.sort_by_key(|n| (n != DEFAULT_LANG, n.clone()));
    let mut out = Vec::new();
    for name in names {
        let folder = split.dir.join(&name);
        let path = folder.join("auto_lang_ann.npy");
        let la = match side::auto_lang_ann(&path) {
            Ok(la) => la,
            Err(e) => {
                split.problems.push(e);
                continue;
            }
        };
        let mut annotations = Vec::with_capacity(la.indx.len());
        for (i, &(start, end)) in la.indx.iter().enumerate() {
            let task = la.task[i].clone();
            let tid = task_id(&task);
            if tid.is_none() {
                split.problems.push(Error::new(
                    &path,
                    format!("annotation {i}: unknown task {task:?}"),
                ));
            }
            let episode = split
                .episode_of(start)
                .filter(|e| end - 1 <= e.end)
                .map(|e| e.index);
            if episode.is_none() && !split.episodes.is_empty() {
                split.problems.push(Error::new(
                    &path,
                    format!("annotation {i} ({task}) covers frames [{start}, {end}), which do not lie inside one episode"),
                ));
            }
            annotations.push(Annotation {
                split: split.name.clone(),
                lang_folder: name.clone(),
                index: i,
                task,
                task_id: tid,
                instruction: la.ann[i].clone(),
                start,
                end,
                episode,
                embedding: la.emb.as_ref().map(|e| e.row(i).to_vec()),
            });
        }
        let emb_path = folder.join("embeddings.npy");
        let task_embeddings = if emb_path.is_file() {
            Some(side::task_embeddings(&emb_path)?)
        } else {
            None
        };
        // An annotated task that embeddings.npy lacks: a language-conditioned evaluation meets
        // a task it has no embedding for. (Embeddings of tasks never annotated are normal: the
        // file lists CALVIN's 34 tasks, a small split annotates fewer.)
        if let Some((_, te)) = &task_embeddings {
            let of_emb: std::collections::BTreeSet<&str> =
                te.iter().map(|t| t.task.as_str()).collect();
            let missing: std::collections::BTreeSet<&str> = la
                .task
                .iter()
                .map(String::as_str)
                .filter(|t| !of_emb.contains(t))
                .collect();
            if !missing.is_empty() {
                split.warnings.push(Error::new(
                    &emb_path,
                    format!(
                        "lists {} tasks but not {} that auto_lang_ann.npy annotates: [{}]",
                        of_emb.len(),
                        missing.len(),
                        missing.into_iter().collect::<Vec<_>>().join(", ")
                    ),
                ));
            }
        }
        out.push(LangFolder {
            name,
            annotations,
            emb_dim: la.emb.as_ref().map(|e| e.dim),
            task_embeddings,
        });
    }
    Ok(out)
}
