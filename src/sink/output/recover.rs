//! A killed run's leftovers: its staging folders removed, and a commit it left half done
//! finished from its intent record.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use crate::error::{IoContext, Result};

use super::*;

/// The staging folder's name prefix inside OUT (when OUT is a mount point of its own).
pub(super) const INNER_STAGING: &str = ".calvin-tool-staging-";

/// Remove the staging folders of dead runs in `dir`: real folders with our prefix only (a
/// symlink of that name is left alone, and nothing is followed).
pub(super) fn remove_dead_staging(dir: &Path, prefix: &str) {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return;
    };
    for e in rd.flatten() {
        let ours = e.file_name().to_string_lossy().starts_with(prefix);
        if ours && e.file_type().is_ok_and(|t| t.is_dir()) {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

/// A commit that a killed run left half done (its intent record is in OUT): finish it from the
/// record while its staging folder still holds the files (they were fsynced before the record
/// was written), so OUT becomes exactly what the killed run would have committed. Without its
/// staging folder the record stays, and the next `--force` replaces every file it lists
/// (moved in or being replaced).
pub(super) fn recover(out: &Path) -> Result<()> {
    let intent = out.join(INTENT);
    if std::fs::symlink_metadata(&intent).is_err() {
        return Ok(());
    }
    let Ok(v) = read_doc(&intent) else {
        // Only an older calvin-tool, dying while writing it, leaves an unreadable one; it had
        // moved nothing yet. It is ours by name: remove it, and say so.
        crate::note!(
            "warning: {}: an unreadable commit record (a run died writing it, before it moved anything): removed",
            intent.display()
        );
        return std::fs::remove_file(&intent).at(&intent);
    };
    let Some(staging) = v.get("staging").and_then(|s| s.as_str()).map(PathBuf::from) else {
        return Ok(());
    };
    // Only a staging folder of ours: beside OUT or inside it (the record is an input too: it
    // must not make us move or remove anything elsewhere), a real folder named as we name them.
    let abs = out.canonicalize().at(out)?;
    let beside = staging
        .parent()
        .is_some_and(|p| Some(p) == abs.parent() || p == abs);
    let ours = beside
        && staging.file_name().is_some_and(|n| {
            let n = n.to_string_lossy();
            n.starts_with('.') && n.contains(".calvin-tool-staging-")
        })
        && std::fs::symlink_metadata(&staging).is_ok_and(|m| m.is_dir());
    if !ours {
        return Ok(());
    }
    let manifests: Vec<String> = listed(&v, "manifests");
    let files = listed(&v, "files");
    let replacing = listed(&v, "replacing");
    for f in files.iter().chain(&replacing) {
        inside(&intent, f)?;
        check_path(out, f)?;
    }
    let keep: BTreeSet<&String> = files.iter().collect();
    for f in files.iter().filter(|f| !manifests.contains(f)) {
        let src = staging.join(f);
        if std::fs::symlink_metadata(&src).is_ok() {
            let dst = out.join(f);
            std::fs::create_dir_all(dst.parent().unwrap_or(out)).at(out)?;
            std::fs::rename(&src, &dst).at(&dst)?;
        }
    }
    for f in replacing
        .iter()
        .filter(|f| !keep.contains(f) && *f != INTENT)
    {
        remove_owned(out, f, &mut BTreeSet::new())?;
    }
    for m in &manifests {
        let src = staging.join(m);
        if std::fs::symlink_metadata(&src).is_ok() {
            std::fs::rename(&src, out.join(m)).at(&out.join(m))?;
        }
    }
    if fsync_on() {
        sync_dir(out)?;
    }
    std::fs::remove_file(&intent).at(&intent)?;
    let _ = std::fs::remove_dir_all(&staging);
    crate::note!(
        "note: {}: finished the commit of a run that was killed while committing ({})",
        out.display(),
        manifests.join(", ")
    );
    Ok(())
}
