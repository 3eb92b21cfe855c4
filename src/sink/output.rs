//! An output transaction: what one command writes into OUT appears whole or not at all.
//!
//! - [`Output::begin`] takes an exclusive lock on OUT (`OUT/.calvin-tool.lock`, `flock`), so a
//!   second calvin-tool writing the same OUT stops at once with the first one's pid, and makes a
//!   private staging folder beside OUT (`.<OUT>.calvin-tool-staging-<pid>-<nanos>`) that every
//!   sink of the run writes into.
//! - [`Output::commit`] runs only after everything succeeded: it fsyncs the new files, records
//!   its intent (`OUT/.calvin-tool-commit.json`), moves each file into OUT, removes the files of
//!   the previous run that the new one does not replace (only files that the old manifest lists:
//!   a user's own files are never touched), renames the command's manifest into place last and
//!   fsyncs the folders. Outputs without their manifest are incomplete by definition.
//! - Dropping an uncommitted `Output` (an error, a panic, a signal) removes the staging folder;
//!   OUT is then as it was. A SIGKILLed run leaves only its staging folder, which the next run on
//!   the same OUT removes (it holds the lock, so no live run owns it).
//!
//! docs/reliability.md states the promises and how they are tested.

use std::collections::BTreeSet;
use std::fs::File;
use std::io::{Read, Seek, Write};
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde_json::json;

use crate::cancel;
use crate::error::{Error, IoContext, Result};

pub const LOCK: &str = ".calvin-tool.lock";
pub const INTENT: &str = ".calvin-tool-commit.json";

/// What a command writes: its manifest (relative to OUT, moved last) and the top-level names it
/// owns (used to tell a fresh OUT from one holding an earlier run's output).
#[derive(Clone, Copy)]
pub struct Spec {
    pub manifest: &'static str,
    pub owns: &'static [&'static str],
}

/// fsyncs finished files in the background while the run goes on, so that the commit has little
/// left to wait for (an MCAP conversion is mostly data the disk has to write anyway).
struct Syncer {
    tx: Option<std::sync::mpsc::Sender<PathBuf>>,
    done: Option<std::thread::JoinHandle<Result<BTreeSet<PathBuf>>>>,
}

impl Syncer {
    fn start() -> Syncer {
        let (tx, rx) = std::sync::mpsc::channel::<PathBuf>();
        let done = std::thread::spawn(move || {
            let mut synced = BTreeSet::new();
            for p in rx {
                File::open(&p).and_then(|h| h.sync_all()).at(&p)?;
                synced.insert(p);
            }
            Ok(synced)
        });
        Syncer {
            tx: Some(tx),
            done: Some(done),
        }
    }

    /// Stop and return the files already synced.
    fn finish(&mut self) -> Result<BTreeSet<PathBuf>> {
        self.tx.take();
        match self.done.take().map(|h| h.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(Error::msg("internal error: the fsync thread panicked")),
            None => Ok(BTreeSet::new()),
        }
    }
}

pub struct Output {
    out: PathBuf,
    syncer: Syncer,
    staging: PathBuf,
    /// Usually one; a merge commits the outputs of several commands as one transaction.
    specs: Vec<Spec>,
    force: bool,
    created_out: bool,
    _lock: File,
    committed: bool,
}

fn staging_prefix(out: &Path) -> String {
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    format!(".{name}.calvin-tool-staging-")
}

/// Take the lock file's flock; `Err` names the holder. The file may have been unlinked by a run
/// that created OUT and failed: then the lock is on a dead inode and is taken again.
fn lock(out: &Path) -> Result<File> {
    let path = out.join(LOCK);
    for _ in 0..10 {
        let mut f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .at(&path)?;
        match f.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let mut pid = String::new();
                let _ = f.read_to_string(&mut pid);
                let pid = pid.trim();
                let who = if pid.is_empty() { "?" } else { pid };
                return Err(Error::new(
                    out,
                    format!(
                        "another calvin-tool is writing OUT (pid {who}); wait for it or choose another --out"
                    ),
                ));
            }
            Err(std::fs::TryLockError::Error(e)) => {
                return Err(Error::new(&path, format!("cannot lock: {e}")))
            }
        }
        let same = match (f.metadata(), std::fs::metadata(&path)) {
            (Ok(a), Ok(b)) => a.ino() == b.ino() && a.dev() == b.dev(),
            _ => false,
        };
        if !same {
            continue;
        }
        f.set_len(0).at(&path)?;
        f.rewind().at(&path)?;
        write!(f, "{}", std::process::id()).at(&path)?;
        return Ok(f);
    }
    Err(Error::new(&path, "the lock file keeps being replaced"))
}

/// Files listed by an earlier run's manifest (and an unfinished commit's intent): the only
/// files `--force` may replace or remove.
fn owned_files(out: &Path, specs: &[Spec]) -> Result<BTreeSet<String>> {
    let mut owned = BTreeSet::new();
    for spec in specs {
        owned.extend(owned_by(out, spec)?);
    }
    Ok(owned)
}

fn owned_by(out: &Path, spec: &Spec) -> Result<BTreeSet<String>> {
    let mut owned = BTreeSet::new();
    for (doc, key) in [(spec.manifest, "files"), (INTENT, "files")] {
        let p = out.join(doc);
        if !p.is_file() {
            continue;
        }
        owned.insert(doc.to_string());
        let text = std::fs::read_to_string(&p).at(&p)?;
        let v: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| Error::new(&p, format!("not a calvin-tool manifest: {e}")))?;
        // An unfinished commit of another command (they share OUT) owns nothing of this one's.
        let mine = |m: &serde_json::Value| m.as_str() == Some(spec.manifest);
        let of_spec = v.get("manifest").is_some_and(mine)
            || v.get("manifests")
                .and_then(|m| m.as_array())
                .is_some_and(|a| a.iter().any(mine));
        if doc == INTENT && !of_spec {
            continue;
        }
        match v.get(key).and_then(|f| f.as_array()) {
            Some(files) => {
                for f in files {
                    let Some(rel) = f.get("path").and_then(|x| x.as_str()).or(f.as_str()) else {
                        continue;
                    };
                    // Never a path outside OUT, whatever a hand-edited manifest says.
                    let inside = Path::new(rel)
                        .components()
                        .all(|c| matches!(c, std::path::Component::Normal(_)));
                    if !inside {
                        return Err(Error::new(
                            &p,
                            format!("lists {rel:?}, which is not a path inside OUT"),
                        ));
                    }
                    owned.insert(rel.to_string());
                }
            }
            // A manifest from before manifests listed their files: everything under the
            // command's own names is its output.
            None => {
                for name in spec.owns {
                    owned.extend(walk(out, &out.join(name))?);
                }
            }
        }
    }
    Ok(owned)
}

/// Regular files below `dir` (or `dir` itself), relative to `base`, sorted.
fn walk(base: &Path, dir: &Path) -> Result<Vec<String>> {
    let mut out = Vec::new();
    fn go(base: &Path, p: &Path, out: &mut Vec<String>) -> Result<()> {
        let md = match std::fs::symlink_metadata(p) {
            Ok(m) => m,
            Err(_) => return Ok(()),
        };
        if md.is_dir() {
            for e in std::fs::read_dir(p).at(p)? {
                go(base, &e.at(p)?.path(), out)?;
            }
        } else {
            let rel = p.strip_prefix(base).unwrap_or(p);
            out.push(rel.to_string_lossy().into_owned());
        }
        Ok(())
    }
    go(base, dir, &mut out)?;
    out.sort();
    Ok(out)
}

/// Files below `dir`, relative to `base` (a manifest's list).
pub fn files_below(base: &Path, dir: &Path) -> Result<Vec<String>> {
    walk(base, dir)
}

pub(crate) fn fsync_on() -> bool {
    std::env::var("CALVIN_TOOL_FSYNC").map_or(true, |v| v != "0")
}

pub(crate) fn sync_dir(d: &Path) -> Result<()> {
    File::open(d).and_then(|f| f.sync_all()).at(d)
}

impl Output {
    /// Lock OUT and open a staging folder for the run. Without `force`, OUT must not hold this
    /// command's output from an earlier run.
    pub fn begin(out: &Path, spec: Spec, force: bool) -> Result<Output> {
        Output::begin_all(out, &[spec], force)
    }

    /// [`Output::begin`] for the outputs of several commands, committed together (a merge).
    pub fn begin_all(out: &Path, specs: &[Spec], force: bool) -> Result<Output> {
        if out.exists() && !out.is_dir() {
            return Err(Error::new(out, "exists and is not a folder"));
        }
        let created_out = !out.exists();
        std::fs::create_dir_all(out).at(out)?;
        let lock = lock(out)?;
        let mut o = Output {
            out: out.to_path_buf(),
            syncer: Syncer::start(),
            staging: PathBuf::new(),
            specs: specs.to_vec(),
            force,
            created_out,
            _lock: lock,
            committed: false,
        };
        if !force {
            let existing: Vec<&str> = o
                .specs
                .iter()
                .flat_map(|sp| std::iter::once(sp.manifest).chain(sp.owns.iter().copied()))
                .filter(|n| out.join(n).exists())
                .collect();
            if let Some(first) = existing.first() {
                return Err(Error::new(
                    out.join(first),
                    "exists: OUT holds output of an earlier run (use --force to replace calvin-tool's files in it)",
                ));
            }
        }
        // Staging folders of runs that died (this run holds the lock, so none is alive).
        // Beside the canonical OUT, so that `--out .` stages in the parent too.
        let abs = out.canonicalize().at(out)?;
        let parent = abs.parent().unwrap_or(&abs).to_path_buf();
        let prefix = staging_prefix(&abs);
        if let Ok(rd) = std::fs::read_dir(&parent) {
            for e in rd.flatten() {
                if e.file_name().to_string_lossy().starts_with(&prefix) {
                    let _ = std::fs::remove_dir_all(e.path());
                }
            }
        }
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        let staging = parent.join(format!("{prefix}{}-{nanos}", std::process::id()));
        std::fs::create_dir(&staging).at(&staging)?;
        cancel::register(staging.clone());
        o.staging = staging;
        Ok(o)
    }

    /// Where the run writes: the staging folder, laid out as OUT will be.
    pub fn dir(&self) -> &Path {
        &self.staging
    }

    /// A file under [`Output::dir`] is complete: fsync it now, in the background (the commit
    /// fsyncs whatever was not handed over here).
    pub fn sync_soon(&self, path: &Path) {
        if fsync_on() {
            if let Some(tx) = &self.syncer.tx {
                let _ = tx.send(path.to_path_buf());
            }
        }
    }

    /// The final OUT.
    pub fn out(&self) -> &Path {
        &self.out
    }

    /// A path under [`Output::dir`], relative (as manifests list files).
    pub fn rel(&self, p: &Path) -> String {
        p.strip_prefix(&self.staging)
            .unwrap_or(p)
            .display()
            .to_string()
    }

    /// Move the staged output into OUT (see the module docs for the order).
    pub fn commit(mut self) -> Result<()> {
        cancel::check()?;
        let new = walk(&self.staging, &self.staging)?;
        for sp in &self.specs {
            if !new.iter().any(|f| f == sp.manifest) {
                return Err(Error::new(
                    self.staging.join(sp.manifest),
                    "the run wrote no manifest (a bug)",
                ));
            }
        }
        let owned = owned_files(&self.out, &self.specs)?;
        for f in &new {
            let dst = self.out.join(f);
            if std::fs::symlink_metadata(&dst).is_ok() && !(self.force && owned.contains(f)) {
                let why = if self.force {
                    "exists and was not written by calvin-tool (no manifest in OUT lists it): move it away or choose another --out"
                } else {
                    "exists (use --force to replace calvin-tool's files in OUT)"
                };
                return Err(Error::new(dst, why));
            }
        }
        // Data first, durably: a run that reports success survives a power loss.
        // (CALVIN_TOOL_FSYNC=0 skips every fsync, for scratch disks; docs/reliability.md.)
        let fsync = fsync_on();
        let synced = self.syncer.finish()?;
        if fsync {
            new.par_iter().try_for_each(|f| {
                let p = self.staging.join(f);
                if synced.contains(&p) {
                    return Ok(());
                }
                File::open(&p).and_then(|h| h.sync_all()).at(&p)
            })?;
        }
        cancel::set_committing(true);
        let r = self.swap(&new, &owned);
        cancel::set_committing(false);
        r?;
        self.committed = true;
        cancel::unregister(&self.staging);
        let _ = std::fs::remove_dir_all(&self.staging);
        Ok(())
    }

    fn swap(&self, new: &[String], owned: &BTreeSet<String>) -> Result<()> {
        let out = &self.out;
        let intent = out.join(INTENT);
        let manifests: Vec<&str> = self.specs.iter().map(|sp| sp.manifest).collect();
        let doc = json!({"manifest": manifests[0], "manifests": manifests, "files": new, "replacing": owned});
        let fsync = fsync_on();
        let mut f = File::create(&intent).at(&intent)?;
        f.write_all(doc.to_string().as_bytes()).at(&intent)?;
        if fsync {
            f.sync_all().at(&intent)?;
            sync_dir(out)?;
        }
        for m in &manifests {
            let manifest = out.join(m);
            if manifest.exists() {
                std::fs::remove_file(&manifest).at(&manifest)?;
            }
        }
        let mut dirs = BTreeSet::new();
        let keep: BTreeSet<&String> = new.iter().collect();
        for f in new.iter().filter(|f| !manifests.contains(&f.as_str())) {
            let (src, dst) = (self.staging.join(f), out.join(f));
            let parent = dst.parent().unwrap_or(out).to_path_buf();
            std::fs::create_dir_all(&parent).at(&parent)?;
            std::fs::rename(&src, &dst).at(&dst)?;
            dirs.insert(parent);
        }
        // The previous run's files that the new output does not replace.
        for f in owned.iter().filter(|f| !keep.contains(f) && *f != INTENT) {
            let p = out.join(f);
            if std::fs::symlink_metadata(&p).is_ok() {
                std::fs::remove_file(&p).at(&p)?;
            }
            let mut d = p.parent();
            while let Some(dir) = d {
                if dir == out.as_path() || std::fs::remove_dir(dir).is_err() {
                    break;
                }
                dirs.insert(dir.parent().unwrap_or(out).to_path_buf());
                d = dir.parent();
            }
        }
        for m in &manifests {
            let (src, manifest) = (self.staging.join(m), out.join(m));
            std::fs::create_dir_all(manifest.parent().unwrap_or(out)).at(out)?;
            std::fs::rename(&src, &manifest).at(&manifest)?;
            dirs.insert(manifest.parent().unwrap_or(out).to_path_buf());
        }
        if fsync {
            for d in dirs.iter().filter(|d| d.exists()) {
                sync_dir(d)?;
            }
        }
        std::fs::remove_file(&intent).at(&intent)?;
        if fsync {
            sync_dir(out)?;
        }
        Ok(())
    }
}

impl Drop for Output {
    fn drop(&mut self) {
        let _ = self.syncer.finish();
        if self.committed {
            return;
        }
        cancel::unregister(&self.staging);
        if !self.staging.as_os_str().is_empty() {
            let _ = std::fs::remove_dir_all(&self.staging);
        }
        // A run that created OUT and failed leaves nothing: not even the folder. (Unlink the
        // lock while holding it; a waiting run sees the inode change and locks anew.)
        if self.created_out {
            let only_lock = std::fs::read_dir(&self.out)
                .map(|rd| rd.flatten().all(|e| e.file_name() == LOCK))
                .unwrap_or(false);
            if only_lock {
                let _ = std::fs::remove_file(self.out.join(LOCK));
                let _ = std::fs::remove_dir(&self.out);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SPEC: Spec = Spec {
        manifest: "manifest.json",
        owns: &["data"],
    };

    fn stage(o: &Output, files: &[(&str, &str)]) {
        for (rel, text) in files {
            let p = o.dir().join(rel);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(p, text).unwrap();
        }
    }

    fn manifest(files: &[&str]) -> String {
        json!({"files": files.iter().map(|f| json!({"path": f})).collect::<Vec<_>>()}).to_string()
    }

    #[test]
    fn commit_replaces_listed_files_keeps_others_and_removes_stale_ones() {
        let t = crate::testing::tempdir().unwrap();
        let out = t.path().join("out");
        let o = Output::begin(&out, SPEC, false).unwrap();
        let m = manifest(&["data/a", "data/old", "manifest.json"]);
        stage(
            &o,
            &[("data/a", "1"), ("data/old", "x"), ("manifest.json", &m)],
        );
        o.commit().unwrap();
        std::fs::write(out.join("data/mine"), "user").unwrap();
        // Without --force an earlier output is refused before anything is staged.
        assert!(Output::begin(&out, SPEC, false).is_err());
        let o = Output::begin(&out, SPEC, true).unwrap();
        let m = manifest(&["data/a", "manifest.json"]);
        stage(&o, &[("data/a", "2"), ("manifest.json", &m)]);
        o.commit().unwrap();
        assert_eq!(std::fs::read_to_string(out.join("data/a")).unwrap(), "2");
        assert!(
            !out.join("data/old").exists(),
            "stale file of the old run removed"
        );
        assert_eq!(
            std::fs::read_to_string(out.join("data/mine")).unwrap(),
            "user"
        );
        assert!(!out.join(INTENT).exists());
        let left: Vec<_> = std::fs::read_dir(t.path()).unwrap().flatten().collect();
        assert_eq!(left.len(), 1, "no staging folder left");
    }

    #[test]
    fn a_file_no_manifest_lists_is_never_overwritten() {
        let t = crate::testing::tempdir().unwrap();
        let out = t.path().join("out");
        std::fs::create_dir_all(out.join("data")).unwrap();
        std::fs::write(out.join("data/a"), "user").unwrap();
        let o = Output::begin(&out, SPEC, true).unwrap();
        stage(
            &o,
            &[("data/a", "new"), ("manifest.json", &manifest(&["data/a"]))],
        );
        let e = o.commit().unwrap_err().to_string();
        assert!(e.contains("was not written by calvin-tool"), "{e}");
        assert_eq!(std::fs::read_to_string(out.join("data/a")).unwrap(), "user");
    }

    #[test]
    fn a_manifest_listing_a_path_outside_out_is_refused() {
        let t = crate::testing::tempdir().unwrap();
        let out = t.path().join("out");
        std::fs::create_dir_all(&out).unwrap();
        std::fs::write(t.path().join("precious"), "keep").unwrap();
        std::fs::write(out.join("manifest.json"), manifest(&["../precious"])).unwrap();
        let o = Output::begin(&out, SPEC, true).unwrap();
        stage(&o, &[("manifest.json", &manifest(&[]))]);
        let e = o.commit().unwrap_err().to_string();
        assert!(e.contains("not a path inside OUT"), "{e}");
        assert!(t.path().join("precious").exists());
    }

    #[test]
    fn a_failed_run_into_a_new_out_leaves_no_folder() {
        let t = crate::testing::tempdir().unwrap();
        let out = t.path().join("new");
        let o = Output::begin(&out, SPEC, false).unwrap();
        stage(&o, &[("data/a", "1")]);
        drop(o);
        assert!(!out.exists());
        assert_eq!(std::fs::read_dir(t.path()).unwrap().count(), 0);
    }

    #[test]
    fn a_second_writer_gets_the_lock_error_with_the_first_ones_pid() {
        let t = crate::testing::tempdir().unwrap();
        let out = t.path().join("out");
        let _first = Output::begin(&out, SPEC, false).unwrap();
        let e = lock(&out).unwrap_err().to_string();
        assert!(
            e.contains(&format!(
                "another calvin-tool is writing OUT (pid {})",
                std::process::id()
            )),
            "{e}"
        );
    }
}
