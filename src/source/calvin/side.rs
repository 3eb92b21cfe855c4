//! CALVIN's side files: `ep_start_end_ids.npy`, `ep_lens.npy`, `scene_info.npy`,
//! `auto_lang_ann.npy` and `embeddings.npy`. The last three are 0-d object arrays holding pickles.

use std::path::Path;

use super::npy::Npy;
use super::pickle::{self, NdArray, Py};
use crate::error::{Error, Result};
use crate::model::Scene;

fn npy<'a>(path: &Path, buf: &'a [u8]) -> Result<Npy<'a>> {
    Npy::parse(buf).map_err(|e| e.in_file(path))
}

/// `ep_start_end_ids.npy`: int (N, 2), inclusive ends, rows as stored (not sorted).
pub fn ep_start_end_ids(path: &Path, buf: Vec<u8>) -> Result<Vec<(u64, u64)>> {
    let n = npy(path, &buf)?;
    let shape = n.header.shape.clone();
    let v = n.to_i64().map_err(|e| e.in_file(path))?;
    if !(shape.len() == 2 && shape[1] == 2 || shape == [2]) {
        return Err(Error::new(
            path,
            format!("shape {}, expected (N, 2)", n.header.shape_str()),
        ));
    }
    v.chunks_exact(2)
        .map(|r| {
            if r[0] < 0 || r[1] < r[0] {
                Err(Error::new(
                    path,
                    format!("bad episode range [{}, {}]", r[0], r[1]),
                ))
            } else {
                Ok((r[0] as u64, r[1] as u64))
            }
        })
        .collect()
}

/// `ep_lens.npy`: 0-d or 1-d int.
pub fn ep_lens(path: &Path, buf: Vec<u8>) -> Result<Vec<i64>> {
    let n = npy(path, &buf)?;
    if n.header.shape.len() > 1 {
        return Err(Error::new(
            path,
            format!("shape {}, expected (N,) or ()", n.header.shape_str()),
        ));
    }
    n.to_i64().map_err(|e| e.in_file(path))
}

/// Decode a pickled 0-d object `.npy` to the object it holds.
pub fn object_npy(path: &Path, buf: Vec<u8>) -> Result<Py> {
    let n = npy(path, &buf)?;
    let body = n.pickle_body().map_err(|e| e.in_file(path))?;
    let (u, len) = (
        pickle::unpickle(body).map_err(|e| e.in_file(path))?,
        body.len(),
    );
    // The file's bytes are copied into the parse; free them before it becomes values.
    drop(buf);
    let v = u.to_py(len).map_err(|e| e.in_file(path))?;
    Ok(match v {
        Py::Array(NdArray {
            descr, mut objects, ..
        }) if descr == "|O" && objects.len() == 1 => objects.remove(0),
        other => other,
    })
}

fn int(v: &Py) -> Option<i64> {
    match v {
        Py::Int(i) => Some(*i),
        _ => None,
    }
}

fn list<'a>(path: &Path, v: Option<&'a Py>, what: &str) -> Result<&'a [Py]> {
    match v {
        Some(Py::List(l)) => Ok(l),
        Some(Py::Array(a)) if !a.objects.is_empty() || a.shape.iter().product::<u64>() == 0 => {
            Ok(&a.objects)
        }
        Some(o) => Err(Error::new(
            path,
            format!("{what} is a {}, expected a list", o.kind()),
        )),
        None => Err(Error::new(path, format!("no {what}"))),
    }
}

fn strings(path: &Path, v: Option<&Py>, what: &str) -> Result<Vec<String>> {
    list(path, v, what)?
        .iter()
        .map(|s| match s {
            Py::Str(s) => Ok(s.clone()),
            o => Err(Error::new(
                path,
                format!("{what} holds a {}, expected str", o.kind()),
            )),
        })
        .collect()
}

/// `scene_info.npy`: `{'calvin_scene_X': [first, last]}`, both inclusive.
pub fn scene_info(path: &Path, buf: Vec<u8>) -> Result<Vec<(Scene, u64, u64)>> {
    let v = object_npy(path, buf)?;
    let Py::Dict(kv) = &v else {
        return Err(Error::new(
            path,
            format!("holds a {}, expected a dict", v.kind()),
        ));
    };
    let mut out = Vec::new();
    for (k, r) in kv {
        let name = match k {
            Py::Str(s) => s,
            o => {
                return Err(Error::new(
                    path,
                    format!("key is a {}, expected a scene name", o.kind()),
                ))
            }
        };
        let scene = Scene::from_calvin(name)
            .ok_or_else(|| Error::new(path, format!("unknown scene {name:?}")))?;
        let r = list(path, Some(r), name)?;
        match (r.first().and_then(int), r.get(1).and_then(int), r.len()) {
            (Some(a), Some(b), 2) if 0 <= a && a <= b => out.push((scene, a as u64, b as u64)),
            _ => {
                return Err(Error::new(
                    path,
                    format!("{name}: expected [first, last] frame ids"),
                ))
            }
        }
    }
    Ok(out)
}

/// An `(N, 1, D)` or `(N, D)` float32 embedding matrix.
#[derive(Debug, Clone, PartialEq)]
pub struct Embeddings {
    pub rows: usize,
    pub dim: usize,
    pub data: Vec<f32>,
}

impl Embeddings {
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }
}

fn embeddings_of(path: &Path, v: &Py, what: &str) -> Result<Embeddings> {
    let Py::Array(a) = v else {
        return Err(Error::new(
            path,
            format!("{what} is a {}, expected a float32 array", v.kind()),
        ));
    };
    if a.descr != "<f4" {
        return Err(Error::new(
            path,
            format!("{what} has dtype '{}', expected '<f4'", a.descr),
        ));
    }
    let (rows, dim) = match a.shape[..] {
        [n, 1, d] | [n, d] => (n as usize, d as usize),
        _ => {
            return Err(Error::new(
                path,
                format!("{what} has shape {:?}, expected (N, 1, D)", a.shape),
            ))
        }
    };
    let data = a
        .data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    Ok(Embeddings { rows, dim, data })
}

/// `auto_lang_ann.npy`.
#[derive(Debug, Clone, PartialEq)]
pub struct LangAnn {
    pub ann: Vec<String>,
    pub task: Vec<String>,
    /// CALVIN's raw `(start, end)`: frames `[start, end)`.
    pub indx: Vec<(u64, u64)>,
    pub emb: Option<Embeddings>,
}

pub fn auto_lang_ann(path: &Path, buf: Vec<u8>) -> Result<LangAnn> {
    let v = object_npy(path, buf)?;
    let lang = v
        .get("language")
        .ok_or_else(|| Error::new(path, "no 'language' key"))?;
    let info = v
        .get("info")
        .ok_or_else(|| Error::new(path, "no 'info' key"))?;
    let ann = strings(path, lang.get("ann"), "language.ann")?;
    let task = strings(path, lang.get("task"), "language.task")?;
    let indx = list(path, info.get("indx"), "info.indx")?
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let pair = match p {
                Py::List(l) if l.len() == 2 => (int(&l[0]), int(&l[1])),
                _ => (None, None),
            };
            match pair {
                (Some(s), Some(e)) if 0 <= s && s < e => Ok((s as u64, e as u64)),
                _ => Err(Error::new(
                    path,
                    format!("info.indx[{i}] is not a (start, end) pair with start < end"),
                )),
            }
        })
        .collect::<Result<Vec<_>>>()?;
    let emb = match lang.get("emb") {
        Some(e) => Some(embeddings_of(path, e, "language.emb")?),
        None => None,
    };
    let n = indx.len();
    if ann.len() != n || task.len() != n || emb.as_ref().is_some_and(|e| e.rows != n) {
        return Err(Error::new(
            path,
            format!(
                "lengths differ: {} ann, {} task, {} indx, {} emb",
                ann.len(),
                task.len(),
                n,
                emb.as_ref().map_or("no".into(), |e| e.rows.to_string())
            ),
        ));
    }
    Ok(LangAnn {
        ann,
        task,
        indx,
        emb,
    })
}

/// One row of `validation/<lang folder>/embeddings.npy`.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskEmbedding {
    pub task: String,
    /// Position within the task's list (one per instruction string).
    pub index: usize,
    pub instruction: String,
    pub embedding: Vec<f32>,
}

pub fn task_embeddings(path: &Path, buf: Vec<u8>) -> Result<(usize, Vec<TaskEmbedding>)> {
    let v = object_npy(path, buf)?;
    let Py::Dict(kv) = &v else {
        return Err(Error::new(
            path,
            format!("holds a {}, expected a dict", v.kind()),
        ));
    };
    let mut out = Vec::new();
    let mut dim = 0;
    for (k, entry) in kv {
        let Py::Str(task) = k else {
            return Err(Error::new(path, "key is not a task name"));
        };
        let e = embeddings_of(
            path,
            entry.get("emb").unwrap_or(&Py::None),
            &format!("{task}.emb"),
        )?;
        // `ann` may be an omegaconf ListConfig in the pickle; the unpickler maps it to a list.
        let ann = strings(path, entry.get("ann"), &format!("{task}.ann"))?;
        if ann.len() != e.rows {
            return Err(Error::new(
                path,
                format!(
                    "{task}: {} ann strings but {} embeddings",
                    ann.len(),
                    e.rows
                ),
            ));
        }
        if dim != 0 && dim != e.dim {
            return Err(Error::new(
                path,
                format!("{task}: embedding width {} differs from {dim}", e.dim),
            ));
        }
        dim = e.dim;
        for (i, a) in ann.into_iter().enumerate() {
            out.push(TaskEmbedding {
                task: task.clone(),
                index: i,
                instruction: a,
                embedding: e.row(i).to_vec(),
            });
        }
    }
    Ok((dim, out))
}

/// Check `statistics.yaml` against the structure CALVIN's loaders read (calvin-format.md 1.7):
/// `robot_obs` and `scene_obs`, each with `mean` and `std` lists of 15 / 24 numbers, and
/// `act_min_bound` / `act_max_bound` of 7 where present. Only that subset of YAML is
/// understood (block or flow lists of plain numbers); the file itself is never rewritten.
pub fn statistics_yaml(bytes: &[u8]) -> std::result::Result<(), String> {
    let text = std::str::from_utf8(bytes).map_err(|e| format!("not UTF-8 text ({e})"))?;
    if text.contains('\t') {
        return Err("holds a tab (YAML indents with spaces)".into());
    }
    let lines: Vec<&str> = text.lines().collect();
    let top = |key: &str| -> Option<usize> {
        lines.iter().position(|l| {
            l.strip_prefix(key)
                .is_some_and(|r| r.starts_with(':') && !l.starts_with(' '))
        })
    };
    for (key, n) in [("robot_obs", 15), ("scene_obs", 24)] {
        let at = top(key).ok_or_else(|| format!("no top-level {key}:"))?;
        let end = (at + 1..lines.len())
            .find(|&i| {
                !lines[i].is_empty() && !lines[i].starts_with(' ') && !lines[i].starts_with('-')
            })
            .unwrap_or(lines.len());
        for sub in ["mean", "std"] {
            let i = (at + 1..end)
                .find(|&i| {
                    let t = lines[i].trim_start().trim_start_matches("- ").trim_start();
                    t.strip_prefix(sub).is_some_and(|r| r.starts_with(':'))
                })
                .ok_or_else(|| format!("{key}: no {sub}:"))?;
            let v = numbers(&lines, i, end).map_err(|e| format!("{key}.{sub}: {e}"))?;
            if v != n {
                return Err(format!("{key}.{sub}: {v} numbers, expected {n}"));
            }
        }
    }
    for key in ["act_min_bound", "act_max_bound"] {
        if let Some(at) = top(key) {
            let v = numbers(&lines, at, lines.len()).map_err(|e| format!("{key}: {e}"))?;
            if v != 7 {
                return Err(format!("{key}: {v} numbers, expected 7"));
            }
        }
    }
    Ok(())
}

/// How many numbers the list after `lines[at]`'s colon holds: `[a, b, ...]` on that line, or
/// `- a` items on the lines after it (not past `end`).
fn numbers(lines: &[&str], at: usize, end: usize) -> std::result::Result<usize, String> {
    let num = |t: &str| -> std::result::Result<(), String> {
        let t = t.trim();
        match t.parse::<f64>() {
            Ok(_) => Ok(()),
            Err(_) if matches!(t, ".nan" | ".inf" | "-.inf" | ".NaN" | ".Inf" | "-.Inf") => Ok(()),
            Err(_) => Err(format!("{t:?} is not a number")),
        }
    };
    let line = lines[at];
    let rest = line[line.find(':').map_or(line.len(), |c| c + 1)..].trim();
    if let Some(flow) = rest.strip_prefix('[') {
        let body = flow
            .strip_suffix(']')
            .ok_or("a [ list that does not close on its line")?;
        let items: Vec<&str> = body.split(',').filter(|x| !x.trim().is_empty()).collect();
        items.iter().try_for_each(|x| num(x))?;
        return Ok(items.len());
    }
    if !rest.is_empty() {
        return Err(format!("{rest:?} where a list was expected"));
    }
    let mut n = 0;
    for l in &lines[at + 1..end] {
        match l.trim_start().strip_prefix('-') {
            Some(item) if item.starts_with(' ') || item.is_empty() => {
                num(item)?;
                n += 1;
            }
            _ => break,
        }
    }
    Ok(n)
}
