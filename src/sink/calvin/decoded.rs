//! `--to calvin` from a source that holds decoded values, not CALVIN's npz members: our MCAP,
//! our Parquet and an archive read from a pipe (DATASET `-`). They hold the four state vectors
//! exactly (float64), so those are what they can give: each frame's npz is written anew from
//! them, members deflated as `np.savez_compressed` does, in CALVIN's order. Side files that are
//! not in the source (MCAP and Parquet keep no `.npy`) are written from what it does keep:
//! episodes, scenes, annotations with their embeddings, validation's task embeddings
//! (docs/calvin-out.md says what differs from CALVIN's own files).

use std::io::Write;
use std::path::Path;

use super::pickle::{object_npy, Val};
use super::Plan;
use crate::error::Result;
use crate::model::{Frame, Scene};
use crate::sink::Written;
use crate::source::calvin::archive::RawMember;
use crate::source::calvin::npz::{Key, KEYS, STATE};
use crate::source::{FrameStore, LangFolder, Split};

/// The members a decoded source can give, in CALVIN's order (`save_step`'s keywords).
pub(super) fn state_keys() -> Vec<&'static str> {
    KEYS.iter()
        .filter(|k| STATE.iter().any(|s| s.name == k.name))
        .map(|k| k.name)
        .collect()
}

/// The frame's value for a state member.
fn values<'a>(f: &'a Frame, name: &str) -> &'a [f64] {
    match name {
        "actions" => &f.actions,
        "rel_actions" => &f.rel_actions,
        "robot_obs" => &f.robot_obs,
        "scene_obs" => &f.scene_obs,
        other => unreachable!("{other} is not a state member (checked by the sink)"),
    }
}

/// `<name>.npy` as numpy writes a float64 vector, deflated as `savez_compressed` deflates it
/// (zlib's default level; the bytes may differ from zlib's, the values cannot).
fn member(name: &str, v: &[f64]) -> RawMember {
    let mut npy = crate::sink::npy::header("<f8", &[v.len() as u64]);
    for x in v {
        npy.extend(x.to_le_bytes());
    }
    let mut z = flate2::write::DeflateEncoder::new(Vec::new(), flate2::Compression::default());
    z.write_all(&npy).expect("in memory");
    RawMember {
        name: format!("{name}.npy"),
        method: 8,
        crc: crc32fast::hash(&npy),
        size: npy.len() as u64,
        data: z.finish().expect("in memory"),
    }
}

/// One frame's npz with the `keys` members (in CALVIN's order).
pub(super) fn frame_npz(f: &Frame, keys: &[Key]) -> Vec<u8> {
    let members: Vec<RawMember> = KEYS
        .iter()
        .filter(|k| keys.iter().any(|x| x.name == k.name))
        .map(|k| member(k.name, values(f, k.name)))
        .collect();
    super::npz::write(&members)
}

fn write(dir: &Path, rel: &str, bytes: &[u8]) -> Result<Written> {
    super::write_side(&dir.join(rel), bytes)
}

/// The split's side files from what a decoded source keeps.
pub(super) fn side_files(s: &Split, plan: &Plan, dir: &Path) -> Result<Vec<Written>> {
    let mut out = Vec::new();
    let n = plan.runs.len() as u64;
    out.push(write(
        dir,
        "ep_start_end_ids.npy",
        &super::int_npy(&[n, 2], plan.runs.iter().flat_map(|&(a, b)| [a, b])),
    )?);
    out.push(write(
        dir,
        "ep_lens.npy",
        &super::int_npy(&[n], plan.runs.iter().map(|&(a, b)| b - a + 1)),
    )?);
    // scene_info: each kept scene's span over the split's episodes (what CALVIN's file gives
    // when its scenes are contiguous, as they are), in frame order. CALVIN has none for
    // validation (scene D), and a reader assumes D there: written only where it says more.
    let mut spans: Vec<(Scene, u64, u64)> = Vec::new();
    for e in s.episodes.iter().filter(|e| plan.scenes.contains(&e.scene)) {
        match spans.iter_mut().find(|x| x.0 == e.scene) {
            Some(x) => (x.1, x.2) = (x.1.min(e.start), x.2.max(e.end)),
            None => spans.push((e.scene, e.start, e.end)),
        }
    }
    if !(s.name == "validation" && spans.iter().all(|x| x.0 == Scene::D)) {
        let d = spans
            .iter()
            .map(|&(sc, a, b)| {
                (
                    Val::Str(format!("calvin_scene_{}", sc.letter())),
                    Val::List(vec![Val::Int(a as i64), Val::Int(b as i64)]),
                )
            })
            .collect();
        out.push(write(dir, "scene_info.npy", &object_npy(&Val::Dict(d)))?);
    }
    if let FrameStore::Mcap(files) = &s.store {
        if s.has_statistics {
            if let Some(yaml) = crate::source::mcap::statistics_yaml(files)? {
                out.push(write(dir, "statistics.yaml", &yaml)?);
            }
        }
    }
    for l in &s.lang {
        let kept = plan.annotations.get(&l.name).cloned().unwrap_or_default();
        if !l.annotations.is_empty() || l.task_embeddings.is_none() {
            let rel = format!("{}/auto_lang_ann.npy", l.name);
            out.push(write(dir, &rel, &object_npy(&lang_ann(l, &kept)))?);
        }
        if let Some((dim, t)) = &l.task_embeddings {
            let rel = format!("{}/embeddings.npy", l.name);
            out.push(write(dir, &rel, &object_npy(&task_embeddings(*dim, t)))?);
        }
    }
    Ok(out)
}

fn f32_array(shape: Vec<u64>, rows: impl Iterator<Item = f32>) -> Val {
    Val::Array {
        descr: "<f4".into(),
        shape,
        data: rows.flat_map(f32::to_le_bytes).collect(),
    }
}

/// `auto_lang_ann.npy` as CALVIN's annotator writes it, with the annotations at positions
/// `kept`: `language` (`ann`, `task`, `emb` (N, 1, D) float32 when the source has embeddings)
/// and `info` (`episodes` empty, `indx` pairs of numpy int64).
fn lang_ann(l: &LangFolder, kept: &[usize]) -> Val {
    let anns: Vec<_> = kept
        .iter()
        .filter_map(|&i| l.annotations.iter().find(|a| a.index == i))
        .collect();
    let s = |v: &str| Val::Str(v.to_string());
    let mut language = vec![
        (
            s("ann"),
            Val::List(anns.iter().map(|a| s(&a.instruction)).collect()),
        ),
        (
            s("task"),
            Val::List(anns.iter().map(|a| s(&a.task)).collect()),
        ),
    ];
    if let Some(d) = l.emb_dim {
        if anns
            .iter()
            .all(|a| a.embedding.as_ref().is_some_and(|e| e.len() == d))
        {
            let rows = anns
                .iter()
                .flat_map(|a| a.embedding.iter().flatten().copied());
            language.push((
                s("emb"),
                f32_array(vec![anns.len() as u64, 1, d as u64], rows),
            ));
        }
    }
    let indx = anns
        .iter()
        .map(|a| Val::Tuple(vec![Val::I64(a.start as i64), Val::I64(a.end as i64)]))
        .collect();
    Val::Dict(vec![
        (s("language"), Val::Dict(language)),
        (
            s("info"),
            Val::Dict(vec![
                (s("episodes"), Val::List(Vec::new())),
                (s("indx"), Val::List(indx)),
            ]),
        ),
    ])
}

/// Validation's `embeddings.npy`: `{task: {'emb': (K, 1, D) float32, 'ann': [instruction, ...]}}`,
/// tasks in the source's order. CALVIN pickles `ann` as an OmegaConf ListConfig; it is written
/// as a plain list (what `list(...)` of it gives), so that loading needs no OmegaConf.
fn task_embeddings(dim: usize, t: &[crate::source::calvin::side::TaskEmbedding]) -> Val {
    let mut tasks: Vec<&str> = Vec::new();
    for e in t {
        if !tasks.contains(&e.task.as_str()) {
            tasks.push(&e.task);
        }
    }
    let s = |v: &str| Val::Str(v.to_string());
    Val::Dict(
        tasks
            .iter()
            .map(|task| {
                let mut rows: Vec<_> = t.iter().filter(|e| e.task == *task).collect();
                rows.sort_by_key(|e| e.index);
                let emb = f32_array(
                    vec![rows.len() as u64, 1, dim as u64],
                    rows.iter().flat_map(|e| e.embedding.iter().copied()),
                );
                let ann = Val::List(rows.iter().map(|e| s(&e.instruction)).collect());
                (s(task), Val::Dict(vec![(s("emb"), emb), (s("ann"), ann)]))
            })
            .collect(),
    )
}
