//! An output transaction: what one command writes into OUT appears whole or not at all.
//!
//! - [`Output::begin`] takes an exclusive lock on OUT (`OUT/.calvin-tool.lock`, `flock`), so a
//!   second calvin-tool writing the same OUT stops at once with the first one's pid, finishes a
//!   commit that a killed run left half done (from its intent record), and makes a private
//!   staging folder that every sink of the run writes into: beside OUT
//!   (`.<OUT>.calvin-tool-staging-<pid>-<random>`), or inside OUT when OUT is a mount point of
//!   its own (a rename cannot cross file systems).
//! - [`Output::commit`] runs only after everything succeeded: it checks every path it will touch
//!   (no symlink or file where a folder of OUT goes), fsyncs the new files, records its intent
//!   (`OUT/.calvin-tool-commit.json`, written whole under a temporary name and renamed), moves
//!   each file into OUT, removes the files of the previous run that the new one does not replace
//!   (only files that the old manifest or intent record lists: a user's own files are never
//!   touched), renames the command's manifest over the old one last, fsyncs the folders and
//!   removes the intent record. An output is complete when its manifest is there and no intent
//!   record is.
//! - Dropping an uncommitted `Output` (an error, a panic, a signal) removes the staging folder;
//!   OUT is then as it was. A SIGKILLed run leaves only its staging folder (and, killed inside
//!   the commit, its intent record): the next run on the same OUT holds the lock, so no live run
//!   owns them; it finishes the commit from the record, then removes the folder.
//!
//! docs/reliability.md states the promises and how they are tested.
//!
//! `lock` (the flock and its holder), `owned` (what earlier runs own, the paths a commit may
//! touch), `files` (listing and hashing), `durable` (fsync), `recover` (a killed run's
//! leftovers), `faults` (test hooks).

mod durable;
mod faults;
mod files;
mod lock;
mod owned;
mod recover;

use std::collections::BTreeSet;
use std::fs::File;
use std::io::Write;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde_json::json;

use crate::cancel;
use crate::error::{Error, IoContext, Result};

use durable::*;
use faults::*;
use files::*;
use lock::*;
use owned::*;
use recover::*;

pub use crate::fsx::LOCK;
pub(crate) use durable::{fsync_on, sync_dir, WriteBehind, WRITE_BEHIND_APPEND};
pub use files::{content_hash, files_below};
pub const INTENT: &str = ".calvin-tool-commit.json";

/// What a command writes: its manifest (relative to OUT, moved last) and the top-level names it
/// owns (used to tell a fresh OUT from one holding an earlier run's output).
#[derive(Clone, Copy)]
pub struct Spec {
    pub manifest: &'static str,
    pub owns: &'static [&'static str],
}

pub struct Output {
    out: PathBuf,
    syncer: Syncer,
    staging: PathBuf,
    /// Usually one; a merge commits the outputs of several commands as one transaction.
    specs: Vec<Spec>,
    force: bool,
    /// The top-level names this run writes, when it writes only some of its command's (a
    /// convert to Parquet keeps an earlier LeRobot export): only their old files are replaced.
    targets: Option<Vec<String>>,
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

impl Output {
    /// Lock OUT and open a staging folder for the run. Without `force`, OUT must not hold this
    /// command's output from an earlier run.
    pub fn begin(out: &Path, spec: Spec, force: bool) -> Result<Output> {
        Output::begin_all(out, &[spec], force)
    }

    /// [`Output::begin`] for the outputs of several commands, committed together (a merge).
    pub fn begin_all(out: &Path, specs: &[Spec], force: bool) -> Result<Output> {
        // The commit's intent record (JSON) names the staging folder beside OUT, and recovery
        // reads it back: a path that is not UTF-8 cannot be written there exactly, so it is
        // refused before anything is created.
        let abs = std::path::absolute(out).unwrap_or_else(|_| out.to_path_buf());
        if abs.to_str().is_none() {
            return Err(Error::new(
                out,
                "is not valid UTF-8 (in it or a folder above it): outputs go to a path whose name is text; rename the folder or choose another OUT",
            ));
        }
        if out.exists() && !out.is_dir() {
            return Err(Error::new(out, "exists and is not a folder"));
        }
        let created_out = std::fs::symlink_metadata(out).is_err();
        crate::fsx::create_dir_registered(out, true, || {
            if created_out {
                cancel::register_created_out(out);
            }
        })?;
        let lock = lock(out)?;
        let mut o = Output {
            out: out.to_path_buf(),
            syncer: Syncer::start(),
            staging: PathBuf::new(),
            specs: specs.to_vec(),
            force,
            targets: None,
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
                // No manifest (nor an unfinished commit's record) lists anything in OUT: what is
                // there is not calvin-tool's, and --force would not replace it either.
                let ours = o
                    .specs
                    .iter()
                    .map(|sp| sp.manifest)
                    .chain([INTENT])
                    .any(|m| out.join(m).exists());
                let why = if ours {
                    "exists: OUT holds output of an earlier run (use --force to replace calvin-tool's files in it)"
                } else {
                    "exists and was not written by calvin-tool (OUT holds no manifest of this command listing it; --force replaces only calvin-tool's own files): move it away or choose another --out"
                };
                return Err(Error::new(out.join(first), why));
            }
        }
        recover(out)?;
        // Staging folders of runs that died (this run holds the lock, so none is alive).
        // Beside the canonical OUT, so that `--out .` stages in the parent too; inside OUT when
        // OUT is a mount point (a Docker volume, a tmpfs): the final renames must not cross file
        // systems (EXDEV), which is known here, before anything is touched.
        let abs = out.canonicalize().at(out)?;
        let parent = abs.parent().unwrap_or(&abs).to_path_buf();
        let prefix = staging_prefix(&abs);
        remove_dead_staging(&parent, &prefix);
        remove_dead_staging(&abs, INNER_STAGING);
        let dev = |p: &Path| std::fs::metadata(p).map(|m| m.dev()).at(p);
        let (base, prefix) = if dev(&abs)? == dev(&parent)? {
            (parent, prefix)
        } else {
            (abs.clone(), INNER_STAGING.to_string())
        };
        let staging = base.join(format!(
            "{prefix}{}-{}",
            std::process::id(),
            crate::fsx::random_hex()
        ));
        crate::fsx::create_dir_registered(&staging, false, || {
            cancel::register(staging.clone(), created_out.then(|| out.to_path_buf()))
        })?;
        o.staging = staging;
        Ok(o)
    }

    /// Where the run writes: the staging folder, laid out as OUT will be.
    pub fn dir(&self) -> &Path {
        &self.staging
    }

    /// OUT itself, where the files will be once committed (for messages naming them).
    pub fn final_dir(&self) -> &Path {
        &self.out
    }

    /// A file under [`Output::dir`] is complete: fsync it now, in the background (the commit
    /// fsyncs whatever was not handed over here).
    pub fn sync_soon(&self, path: &Path) {
        if fsync_on() {
            self.syncer.send(path);
        }
    }

    /// Write the command's manifest into the staging folder. A shard's manifest (one with a
    /// `shard` record) also gets each listed file's content hash (`xxh3`), which `merge`
    /// verifies: a shard edited or damaged after it was written is refused, not merged.
    /// This run writes only these top-level names of OUT: an earlier run's files elsewhere
    /// (say `lerobot/`, hours of encoded video) stay, and stay listed in the new manifest.
    pub fn replace_only(&mut self, targets: &[&str]) {
        self.targets = Some(targets.iter().map(|t| t.to_string()).collect());
    }

    /// Whether an old file is replaced by this run (rather than kept).
    fn replaces(&self, rel: &str) -> bool {
        let top = rel.split('/').next().unwrap_or(rel);
        self.targets
            .as_ref()
            .is_none_or(|t| t.iter().any(|x| x == top))
            || self.specs.iter().any(|sp| sp.manifest == rel)
            || rel == INTENT
    }

    /// The old manifest's entries of files this run keeps (present, listed, not replaced).
    fn kept_entries(&self, name: &str) -> Result<(Vec<serde_json::Value>, serde_json::Value)> {
        let old = self.out.join(name);
        let none = || Ok((Vec::new(), serde_json::Value::Null));
        if self.targets.is_none() || !old.is_file() {
            return none();
        }
        let spec = self.specs.iter().find(|sp| sp.manifest == name);
        let owned = match spec {
            Some(sp) => owned_by(&self.out, sp)?,
            None => return none(),
        };
        let doc = read_doc(&old)?;
        let kept = doc
            .get("files")
            .and_then(|f| f.as_array())
            .map(|a| {
                a.iter()
                    .filter(|f| {
                        let rel = f.get("path").and_then(|x| x.as_str()).or(f.as_str());
                        rel.is_some_and(|r| {
                            owned.contains(r)
                                && !self.replaces(r)
                                && std::fs::symlink_metadata(self.out.join(r))
                                    .is_ok_and(|m| m.is_file())
                        })
                    })
                    .cloned()
                    .collect()
            })
            .unwrap_or_default();
        Ok((kept, doc.get("source").cloned().unwrap_or_default()))
    }

    pub fn write_manifest(&self, name: &str, mut doc: serde_json::Value) -> Result<()> {
        let (kept, source) = self.kept_entries(name)?;
        if !kept.is_empty() {
            let mut tops: Vec<String> = kept
                .iter()
                .filter_map(|f| f.get("path").and_then(|x| x.as_str()).or(f.as_str()))
                .map(|r| r.split('/').next().unwrap_or(r).to_string())
                .collect();
            tops.sort();
            tops.dedup();
            // Listed so that they stay owned, and said so: they may come from another source.
            doc["kept_from_earlier_run"] = json!({"outputs": tops, "source": source});
            if let Some(files) = doc["files"].as_array_mut() {
                files.extend(kept);
            }
        }
        if !doc["shard"].is_null() {
            if let Some(files) = doc["files"].as_array_mut() {
                let hashes: Vec<Option<String>> = files
                    .par_iter()
                    .map(|f| {
                        let rel = f["path"].as_str().or(f.as_str())?;
                        let p = self.staging.join(rel);
                        p.is_file().then(|| content_hash(&p))
                    })
                    .collect::<Vec<_>>()
                    .into_iter()
                    .map(|r| r.transpose())
                    .collect::<Result<_>>()?;
                for (f, h) in files.iter_mut().zip(hashes) {
                    if let Some(h) = h {
                        if let Some(rel) = f.as_str() {
                            *f = json!({"path": rel});
                        }
                        f["xxh3"] = serde_json::Value::String(h);
                    }
                }
            }
        }
        crate::sink::write_json(&self.staging.join(name), &doc)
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
        wait_point();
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
        // Every path the commit will write or remove, checked before the first is touched.
        for f in new.iter().chain(&owned) {
            check_path(&self.out, f)?;
        }
        // Data first, durably: a run that reports success survives a power loss.
        // (CALVIN_TOOL_FSYNC=0 skips every fsync, for scratch disks; docs/reliability.md.)
        let fsync = fsync_on();
        let synced = self.syncer.finish()?;
        if fsync {
            let left: Vec<PathBuf> = new
                .iter()
                .map(|f| self.staging.join(f))
                .filter(|p| !synced.contains(p))
                .collect();
            durable::sync_files(&left)?;
        }
        // From here a signal waits for the commit (or, arrived just before, stops it here).
        cancel::begin_commit()?;
        // Only the targets this run writes are replaced; an earlier run's others stay.
        let replaced: BTreeSet<String> =
            owned.iter().filter(|f| self.replaces(f)).cloned().collect();
        let r = self.swap(&new, &replaced);
        cancel::end_commit(r.is_ok());
        if let Err(e) = r {
            if std::fs::symlink_metadata(self.out.join(INTENT)).is_ok() {
                // Half moved: the staging folder and the record are what finishes it.
                self.committed = true;
                cancel::unregister(&self.staging);
                return Err(Error {
                    path: e.path,
                    detail: format!(
                        "{}; the commit stopped half way: the next calvin-tool run on OUT finishes it from {INTENT}",
                        e.detail
                    ),
                    advised: true,
                });
            }
            return Err(e);
        }
        self.committed = true;
        // What is left in staging (the replaced files) is removed while it is still registered:
        // a forced stop that lands now (a second signal that waited for the commit) exits the
        // process, and it must find and remove the folder itself rather than cut this removal
        // short and leave it (test_signals_at_any_moment, a double SIGINT just after a commit).
        let _ = std::fs::remove_dir_all(&self.staging);
        cancel::unregister(&self.staging);
        Ok(())
    }

    fn swap(&self, new: &[String], owned: &BTreeSet<String>) -> Result<()> {
        let out = &self.out;
        let intent = out.join(INTENT);
        let manifests: Vec<&str> = self.specs.iter().map(|sp| sp.manifest).collect();
        let doc = json!({
            "manifest": manifests[0], "manifests": manifests, "files": new, "replacing": owned,
            "staging": self.staging,
        });
        let fsync = fsync_on();
        // The record is written whole under a temporary name and renamed: a full disk fails
        // here with OUT untouched, never leaves an empty record.
        let tmp = crate::fsx::temp_name(&intent);
        let written = (|| {
            let mut f = crate::fsx::create_new(&tmp)?;
            f.write_all(doc.to_string().as_bytes()).at(&tmp)?;
            if fsync {
                f.sync_all().at(&tmp)?;
            }
            std::fs::rename(&tmp, &intent).at(&intent)
        })();
        if written.is_err() {
            let _ = std::fs::remove_file(&tmp);
        }
        written?;
        if fsync {
            sync_dir(out)?;
        }
        let mut step = 0;
        fault_point(&mut step);
        // The old manifest stays until the new files are in place; the intent record marks OUT
        // incomplete meanwhile, and the next run finishes the commit from it.
        let mut dirs = BTreeSet::new();
        let keep: BTreeSet<&String> = new.iter().collect();
        for f in new.iter().filter(|f| !manifests.contains(&f.as_str())) {
            let (src, dst) = (self.staging.join(f), out.join(f));
            let parent = dst.parent().unwrap_or(out).to_path_buf();
            std::fs::create_dir_all(&parent).at(&parent)?;
            std::fs::rename(&src, &dst).at(&dst)?;
            dirs.insert(parent);
            fault_point(&mut step);
        }
        // The previous run's files that the new output does not replace.
        for f in owned.iter().filter(|f| !keep.contains(f) && *f != INTENT) {
            remove_owned(out, f, &mut dirs)?;
            fault_point(&mut step);
        }
        for m in &manifests {
            let (src, manifest) = (self.staging.join(m), out.join(m));
            std::fs::create_dir_all(manifest.parent().unwrap_or(out)).at(out)?;
            std::fs::rename(&src, &manifest).at(&manifest)?;
            dirs.insert(manifest.parent().unwrap_or(out).to_path_buf());
            fault_point(&mut step);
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
        // Removed while still registered: a forced stop that lands now removes it too (and
        // exits) instead of leaving this removal half done.
        // Tried again while it is still there: a worker that was writing into it when the run
        // stopped can make one removal fail (ENOTEMPTY), and an unregistered folder that is left
        // is one a forced stop no longer knows to remove (seen once in a CI run of
        // test_signals_at_any_moment: a double SIGINT into a fresh OUT left a staging folder).
        if !self.staging.as_os_str().is_empty() {
            for _ in 0..50 {
                if std::fs::remove_dir_all(&self.staging).is_ok()
                    || std::fs::symlink_metadata(&self.staging).is_err()
                {
                    break;
                }
                std::thread::sleep(std::time::Duration::from_millis(10));
            }
        }
        cancel::unregister(&self.staging);
        // A run that created OUT and failed leaves nothing: not even the folder. (Unlink the
        // lock while holding it; a waiting run sees the inode change and locks anew.)
        if self.created_out {
            cancel::remove_if_only_lock(&self.out);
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
