//! What earlier runs own in OUT (the files their manifests and intent records list: the only
//! ones `--force` replaces or removes), and the paths a commit may touch.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use crate::error::{Error, IoContext, Result};

use super::*;

/// Files listed by an earlier run's manifest (and an unfinished commit's intent): the only
/// files `--force` may replace or remove.
pub(super) fn owned_files(out: &Path, specs: &[Spec]) -> Result<BTreeSet<String>> {
    let mut owned = BTreeSet::new();
    for spec in specs {
        owned.extend(owned_by(out, spec)?);
    }
    Ok(owned)
}

pub(super) fn owned_by(out: &Path, spec: &Spec) -> Result<BTreeSet<String>> {
    let mut owned = BTreeSet::new();
    for doc in [spec.manifest, INTENT] {
        let p = out.join(doc);
        if !p.is_file() {
            continue;
        }
        owned.insert(doc.to_string());
        let v = match read_doc(&p) {
            Ok(v) => v,
            // An intent record is only ever renamed into place whole: an unreadable one is from
            // an older calvin-tool that died writing it, before it moved anything.
            Err(_) if doc == INTENT => continue,
            Err(e) => return Err(e),
        };
        // An unfinished commit of another command (they share OUT) owns nothing of this one's.
        let mine = |m: &serde_json::Value| m.as_str() == Some(spec.manifest);
        let of_spec = v.get("manifest").is_some_and(mine)
            || v.get("manifests")
                .and_then(|m| m.as_array())
                .is_some_and(|a| a.iter().any(mine));
        if doc == INTENT && !of_spec {
            continue;
        }
        // An intent record owns what it was moving in and what it was replacing: a kill in
        // between leaves both kinds in OUT.
        let keys: &[&str] = if doc == INTENT {
            &["files", "replacing"]
        } else {
            &["files"]
        };
        if v.get("files").and_then(|f| f.as_array()).is_none() {
            // A manifest from before manifests listed their files: everything under the
            // command's own names is its output.
            for name in spec.owns {
                owned.extend(walk(out, &out.join(name))?);
            }
            continue;
        }
        for key in keys {
            for rel in listed(&v, key) {
                inside(&p, &rel)?;
                owned.insert(rel);
            }
        }
    }
    Ok(owned)
}

pub(super) fn read_doc(p: &Path) -> Result<serde_json::Value> {
    let text = crate::fsx::read_input_text(p).at(p)?;
    serde_json::from_str(&text)
        .map_err(|e| Error::new(p, format!("not a calvin-tool manifest: {e}")))
}

/// The paths a manifest or intent record lists under `key` (`{"path": ..}` objects or strings).
pub(super) fn listed(v: &serde_json::Value, key: &str) -> Vec<String> {
    v.get(key)
        .and_then(|f| f.as_array())
        .map(|a| {
            a.iter()
                .filter_map(|f| f.get("path").and_then(|x| x.as_str()).or(f.as_str()))
                .map(str::to_string)
                .collect()
        })
        .unwrap_or_default()
}

/// Never a path outside OUT, whatever a hand-edited manifest says.
pub(super) fn inside(doc: &Path, rel: &str) -> Result<()> {
    let ok = !rel.is_empty()
        && Path::new(rel)
            .components()
            .all(|c| matches!(c, std::path::Component::Normal(_)));
    if ok {
        Ok(())
    } else {
        Err(Error::new(
            doc,
            format!("lists {rel:?}, which is not a path inside OUT"),
        ))
    }
}

/// `OUT/rel` may be written or removed: every folder between OUT and it is a real folder (or
/// not there yet), never a symlink, which would take the write or the removal outside OUT.
/// Checked for every path before a commit touches anything.
pub(super) fn check_path(out: &Path, rel: &str) -> Result<()> {
    let mut p = out.to_path_buf();
    let comps: Vec<_> = Path::new(rel).components().collect();
    for (i, c) in comps.iter().enumerate() {
        p.push(c);
        let last = i + 1 == comps.len();
        match std::fs::symlink_metadata(&p) {
            Err(_) => return Ok(()),
            Ok(m) if m.file_type().is_symlink() && !last => {
                return Err(Error::new(
                    &p,
                    format!("is a symbolic link inside OUT, and calvin-tool would write or remove {rel} through it: calvin-tool never follows links inside OUT; remove the link"),
                ))
            }
            Ok(m) if !last && !m.is_dir() => {
                return Err(Error::new(
                    &p,
                    format!("is a file where calvin-tool needs a folder (for {rel}): move it away"),
                ))
            }
            Ok(m) if last && m.is_dir() => {
                return Err(Error::new(
                    &p,
                    "is a folder where calvin-tool writes a file: move it away",
                ))
            }
            Ok(_) => {}
        }
    }
    Ok(())
}

/// Remove an earlier run's file and the folders it leaves empty (up to OUT).
pub(super) fn remove_owned(out: &Path, f: &str, dirs: &mut BTreeSet<PathBuf>) -> Result<()> {
    let p = out.join(f);
    if std::fs::symlink_metadata(&p).is_ok() {
        std::fs::remove_file(&p).at(&p)?;
    }
    let mut d = p.parent();
    while let Some(dir) = d {
        if dir == out || std::fs::remove_dir(dir).is_err() {
            break;
        }
        dirs.insert(dir.parent().unwrap_or(out).to_path_buf());
        d = dir.parent();
    }
    Ok(())
}
