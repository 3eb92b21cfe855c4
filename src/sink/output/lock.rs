//! The OUT lock: an exclusive flock on `OUT/.calvin-tool.lock`, and who holds it.

use std::fs::File;
use std::os::unix::fs::MetadataExt;
use std::path::Path;

use crate::error::{Error, IoContext, Result};

use super::*;

/// Take the lock file's flock; `Err` names the holder. The file may have been unlinked by a run
/// that created OUT and failed: then the lock is on a dead inode and is taken again.
pub(super) fn lock(out: &Path) -> Result<File> {
    let path = out.join(LOCK);
    for _ in 0..10 {
        let f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .at(&path)?;
        match f.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let who = f
                    .metadata()
                    .ok()
                    .and_then(|m| lock_holder(m.dev(), m.ino()));
                let who = who.map_or("?".to_string(), |p| p.to_string());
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
        // Empty, so that two identical runs leave byte-identical trees (the holder's pid is
        // found in /proc/locks instead); an older version's pid is cleared.
        if f.metadata().is_ok_and(|m| m.len() > 0) {
            f.set_len(0).at(&path)?;
        }
        return Ok(f);
    }
    Err(Error::new(&path, "the lock file keeps being replaced"))
}

/// The pid holding a flock on the file `dev:ino`, from Linux's /proc/locks
/// (`1: FLOCK  ADVISORY  WRITE 4242 08:01:1234 0 EOF`; device numbers in hex).
pub(super) fn lock_holder(dev: u64, ino: u64) -> Option<u32> {
    let text = std::fs::read_to_string("/proc/locks").ok()?;
    let (major, minor) = (libc::major(dev), libc::minor(dev));
    text.lines().find_map(|l| {
        let f: Vec<&str> = l.split_whitespace().collect();
        let (kind, pid, id) = (*f.get(1)?, f.get(4)?, f.get(5)?);
        let mut parts = id.split(':');
        let maj = u32::from_str_radix(parts.next()?, 16).ok()?;
        let min = u32::from_str_radix(parts.next()?, 16).ok()?;
        let i: u64 = parts.next()?.parse().ok()?;
        (kind == "FLOCK" && maj == major && min == minor && i == ino)
            .then(|| pid.parse().ok())
            .flatten()
    })
}
