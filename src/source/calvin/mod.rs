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
pub mod tree;

use std::path::Path;

use super::{Dataset, FrameStore, LangFolder, ReadOptions, Split, DEFAULT_LANG, SPLITS};
use crate::error::{Error, Result};
use crate::model::{task_id, Annotation, Episode, Scene};
pub use tree::Tree;

/// Open a CALVIN root or split folder.
pub fn open(path: &Path, opts: &ReadOptions) -> Result<Dataset> {
    if !path.is_dir() {
        return Err(Error::new(
            path,
            "not a folder (expected a CALVIN dataset root or split folder)",
        ));
    }
    open_in(&Tree::Disk, path, opts)
}

/// The CALVIN dataset in the archive `tree` (a zip opened by `source::zip`, in place or from a
/// pipe): at `inner` in it when given (a path that starts with the archive's), else at the
/// folder holding its splits. The zip reader hands its archive up and this reads the layout in
/// it, so that `source::zip` never calls back into the CALVIN reader.
pub fn open_archive(tree: &Tree, inner: Option<&Path>, opts: &ReadOptions) -> Result<Dataset> {
    let root = match inner {
        Some(r) if tree.is_dir(r) => r.to_path_buf(),
        Some(r) => {
            return Err(Error::new(
                r,
                format!("no such folder in {}", tree.root().display()),
            ))
        }
        None => tree::archive_root(tree)?,
    };
    open_in(tree, &root, opts)
}

/// Open the CALVIN layout at `path` of `tree` (a folder, or the root inside an archive).
pub fn open_in(tree: &Tree, path: &Path, opts: &ReadOptions) -> Result<Dataset> {
    let mut splits = Vec::new();
    // In an archive, a split is a folder with frames or ep_start_end_ids.npy (a truncated
    // one may lack the side file); on disk, the side file marks it.
    let is_split = |d: &Path| {
        tree.is_file(&d.join("ep_start_end_ids.npy"))
            || (tree.is_archive() && !tree.frame_ids(d).unwrap_or_default().is_empty())
    };
    if is_split(path) {
        let name = match path.file_name().and_then(|n| n.to_str()) {
            Some(n @ ("training" | "validation")) => n.to_string(),
            _ => "training".to_string(),
        };
        splits.push(open_split(tree, path, &name, opts.scene)?);
    } else {
        for name in SPLITS {
            let dir = path.join(name);
            if is_split(&dir) {
                splits.push(open_split(tree, &dir, name, opts.scene)?);
            } else if tree.is_dir(&dir) && !tree.is_archive() {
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

/// Recordings of a split whose `ep_start_end_ids.npy` did not arrive: runs of consecutive
/// frame numbers.
fn runs_of(frames: &[u64]) -> Vec<(u64, u64)> {
    let mut out: Vec<(u64, u64)> = Vec::new();
    for &f in frames {
        match out.last_mut() {
            Some((_, e)) if *e + 1 == f => *e = f,
            _ => out.push((f, f)),
        }
    }
    out
}

/// Recordings (and annotations per frame) a split may have beyond its frames present: a
/// truncated archive or a folder with missing frames lists recordings whose frames are gone.
const SLACK_ROWS: u64 = 1 << 16;

/// The most bytes side file `file` can sensibly have for a split with `frames` frame files,
/// checked before the file is read (or inflated). More recordings than frames is impossible (a
/// recording holds a frame), so a lying `ep_start_end_ids.npy` of 56 M zero rows in a 1.8 MB
/// archive is refused before anything is allocated from it. Annotations may overlap (many per
/// frame), so theirs is a floor well above CALVIN's (~30 MB for task_ABC_D with 384-d
/// embeddings) plus 4 KiB a frame; what parsing them costs is bounded by the file's size
/// (docs/reliability.md).
pub fn side_limit(file: &str, frames: usize) -> u64 {
    let rows = frames as u64 + SLACK_ROWS;
    let header = npy::MAX_HEADER as u64 + npy::PREAMBLE as u64;
    let limit = match file {
        "ep_start_end_ids.npy" => header + 16 * rows,
        "ep_lens.npy" => header + 8 * rows,
        "scene_info.npy" => 1 << 20,
        "statistics.yaml" | "embeddings.npy" => 64 << 20,
        _ => (256 << 20) + 4096 * frames as u64,
    };
    limit.min(super::zipfmt::SIDE_LIMIT)
}

/// `assumed`: the scene a user names (`--scene`) for training splits whose `scene_info.npy`
/// is missing.
fn open_split(tree: &Tree, dir: &Path, name: &str, assumed: Option<Scene>) -> Result<Split> {
    let ids_path = dir.join("ep_start_end_ids.npy");
    let mut problems = Vec::new();
    let mut notes = Vec::new();
    let mut incomplete = Vec::new();
    // One listing of the folder (500k entries in CALVIN on disk): frame files and the rest.
    let (frame_files, listed) = tree.listing(dir)?;
    let n_frames = frame_files.len();
    let read = |p: &Path| {
        let file = p.file_name().and_then(|f| f.to_str()).unwrap_or("");
        tree.read(p, side_limit(file, n_frames)).map_err(|e| {
            if e.detail.contains("more than") {
                Error::new(
                    p,
                    format!(
                        "{}; the split has {n_frames} frame files, so this file cannot be CALVIN's",
                        e.detail
                    ),
                )
            } else {
                e
            }
        })
    };
    // Special files where side files belong (a FIFO would block, a socket cannot be read) are
    // problems that name the file, not a silent "absent".
    for side in [
        "ep_start_end_ids.npy",
        "ep_lens.npy",
        "scene_info.npy",
        "statistics.yaml",
    ] {
        let p = dir.join(side);
        if let Some(kind) = tree.special_file(&p) {
            problems.push(Error::new(&p, format!("is a {kind}, not a file")));
        }
    }
    let rows = if tree.is_file(&ids_path) {
        side::ep_start_end_ids(&ids_path, read(&ids_path)?)?
    } else {
        let runs = runs_of(&frame_files);
        incomplete.push(Error::new(
            &ids_path,
            format!(
                "not in the archive: its {} recordings are taken from runs of consecutive frame numbers",
                runs.len()
            ),
        ));
        runs
    };

    let lens_path = dir.join("ep_lens.npy");
    let ep_lens = if tree.is_file(&lens_path) {
        match read(&lens_path).and_then(|b| side::ep_lens(&lens_path, b)) {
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
    let scene_info = if tree.is_file(&si_path) {
        Some(side::scene_info(&si_path, read(&si_path)?)?)
    } else {
        None
    };
    let scene_missing = scene_info.is_none() && name != "validation" && assumed.is_none();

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
            // The user says which (a truncated archive whose scene_info.npy did not arrive).
            None if assumed.is_some() => assumed,
            None if tree.truncation().is_some() => None,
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

    if scene_missing && tree.truncation().is_some() {
        incomplete.push(Error::new(
            &si_path,
            format!(
                "not in the archive: the scene of the {} recordings is unknown, so the split is left out (name it with --scene A|B|C|D)",
                sorted.len()
            ),
        ));
    }
    if let (Some(sc), None, true) = (assumed, &scene_info, name != "validation") {
        notes.push(format!(
            "{}: missing; every recording is taken to be scene {} (--scene)",
            si_path.display(),
            sc.letter()
        ));
    }
    let mut lang_names: Vec<String> = listed
        .into_iter()
        .filter(|(n, d)| *d && n.starts_with("lang_"))
        .map(|(n, _)| n)
        .filter(|n| tree.is_file(&dir.join(n).join("auto_lang_ann.npy")))
        .collect();
    lang_names.sort();
    if tree.truncation().is_some() && !lang_names.iter().any(|n| n == DEFAULT_LANG) {
        incomplete.push(Error::new(
            dir.join(DEFAULT_LANG).join("auto_lang_ann.npy"),
            "not in the archive: the split has no language annotations",
        ));
    }
    let missing = missing_ranges(&episodes, &frame_files);

    // statistics.yaml: checked (validate reports a bad one), never needed to convert.
    let stats_path = dir.join("statistics.yaml");
    let mut warnings = Vec::new();
    let has_statistics = tree.is_file(&stats_path);
    if has_statistics {
        let r = read(&stats_path)
            .map_err(|e| e.detail)
            .and_then(|b| side::statistics_yaml(&b));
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
        has_statistics,
        frame_files,
        problems,
        missing,
        warnings,
        notes,
        incomplete,
        store: FrameStore::Npz(dir.to_path_buf()),
        tree: tree.clone(),
    };
    split.lang = lang_folders(&mut split, lang_names, n_frames)?;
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
fn lang_folders(
    split: &mut Split,
    mut names: Vec<String>,
    n_frames: usize,
) -> Result<Vec<LangFolder>> {
    names.sort_by_key(|n| (n != DEFAULT_LANG, n.clone()));
    let mut out = Vec::new();
    for name in names {
        let folder = split.dir.join(&name);
        let path = folder.join("auto_lang_ann.npy");
        let la = match split
            .tree
            .read(&path, side_limit("auto_lang_ann.npy", n_frames))
            .and_then(|b| side::auto_lang_ann(&path, b))
        {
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
        let task_embeddings = if split.tree.is_file(&emb_path) {
            let b = split
                .tree
                .read(&emb_path, side_limit("embeddings.npy", n_frames))?;
            Some(side::task_embeddings(&emb_path, b)?)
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
