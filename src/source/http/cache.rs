//! What was fetched of one remote archive, kept on disk so that a killed or failed run, rerun,
//! fetches only the rest: `DIR/<key>/data`, a sparse file as long as the archive holding the
//! bytes fetched at their own offsets, and `DIR/<key>/have`, a journal of the ranges written
//! (16 bytes each, appended after the bytes are written; a record torn by a kill is ignored, its
//! bytes fetched again). `<key>` is an xxh3 of the URL, the server's ETag / Last-Modified and
//! the size: a file changed on the server is a new key, never mixed with the old bytes.
//! One run at a time uses a key (`flock`); another is told so.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::os::unix::fs::FileExt;
use std::os::unix::io::AsRawFd;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use crate::error::{Error, Result};

pub struct Cache {
    pub dir: PathBuf,
    data: File,
    journal: Mutex<File>,
    /// Ranges held, merged: start -> end (exclusive).
    have: Mutex<BTreeMap<u64, u64>>,
    len: u64,
}

/// The default cache folder: `$XDG_CACHE_HOME/calvin-tool/http`, else `~/.cache/calvin-tool/http`.
pub fn default_dir() -> Option<PathBuf> {
    let base = std::env::var_os("XDG_CACHE_HOME")
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
        .or_else(|| {
            std::env::var_os("HOME")
                .filter(|v| !v.is_empty())
                .map(|h| PathBuf::from(h).join(".cache"))
        })?;
    Some(base.join("calvin-tool").join("http"))
}

/// Insert `[a, b)` into a merged range set.
pub fn insert(set: &mut BTreeMap<u64, u64>, mut a: u64, mut b: u64) {
    if a >= b {
        return;
    }
    // Merge with every range that touches [a, b).
    let touching: Vec<(u64, u64)> = set
        .range(..=b)
        .rev()
        .take_while(|&(_, &e)| e >= a)
        .map(|(&s, &e)| (s, e))
        .collect();
    for (s, e) in touching {
        set.remove(&s);
        a = a.min(s);
        b = b.max(e);
    }
    set.insert(a, b);
}

/// The parts of `[a, b)` not in the set, in order.
pub fn missing(set: &BTreeMap<u64, u64>, a: u64, b: u64) -> Vec<(u64, u64)> {
    let mut out = Vec::new();
    let mut at = a;
    // The range starting at or before `a` may cover its start.
    if let Some((_, &e)) = set.range(..=a).next_back() {
        at = at.max(e.min(b));
    }
    for (&s, &e) in set.range(a..b) {
        if s > at {
            out.push((at, s.min(b)));
        }
        at = at.max(e.min(b));
        if at >= b {
            break;
        }
    }
    if at < b {
        out.push((at, b));
    }
    out
}

impl Cache {
    /// Open (or make) the cache of an archive of `len` bytes under `root`; `about` (URL and
    /// validators) is written beside it for a person looking in the folder.
    pub fn open(root: &Path, key: &str, len: u64, about: &str) -> Result<Cache> {
        let dir = root.join(key);
        std::fs::create_dir_all(&dir)
            .map_err(|e| Error::new(&dir, format!("cannot make the --cache folder: {e}")))?;
        let jpath = dir.join("have");
        let journal = OpenOptions::new()
            .read(true)
            .append(true)
            .create(true)
            .open(&jpath)
            .map_err(|e| Error::new(&jpath, format!("cannot open: {e}")))?;
        // SAFETY: flock on a descriptor we own; no memory is involved.
        if unsafe { libc::flock(journal.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            return Err(Error::new(
                &dir,
                "this archive's cache is in use by another calvin-tool run: wait for it to end, or give that run or this one another --cache",
            ));
        }
        let dpath = dir.join("data");
        let data = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&dpath)
            .map_err(|e| Error::new(&dpath, format!("cannot open: {e}")))?;
        let held = data.metadata().map(|m| m.len()).unwrap_or(0);
        if held != len {
            // A sparse file: only the bytes fetched take room.
            data.set_len(len)
                .map_err(|e| Error::new(&dpath, format!("cannot size the cache file: {e}")))?;
        }
        let mut have = BTreeMap::new();
        if held == len {
            let bytes = std::fs::read(&jpath).unwrap_or_default();
            for r in bytes.chunks_exact(16) {
                let a = u64::from_le_bytes(r[..8].try_into().expect("8 bytes"));
                let b = u64::from_le_bytes(r[8..].try_into().expect("8 bytes"));
                if a < b && b <= len {
                    insert(&mut have, a, b);
                }
            }
        }
        // The journal rewritten merged (one record a range): it does not grow run after run.
        let mut compact = Vec::with_capacity(have.len() * 16);
        for (&a, &b) in &have {
            compact.extend_from_slice(&a.to_le_bytes());
            compact.extend_from_slice(&b.to_le_bytes());
        }
        journal
            .set_len(0)
            .and_then(|_| (&journal).write_all(&compact))
            .map_err(|e| Error::new(&jpath, format!("cannot write: {e}")))?;
        let _ = std::fs::write(dir.join("source.txt"), about);
        Ok(Cache {
            dir,
            data,
            journal: Mutex::new(journal),
            have: Mutex::new(have),
            len,
        })
    }

    pub fn missing(&self, a: u64, b: u64) -> Vec<(u64, u64)> {
        missing(&self.have.lock().unwrap_or_else(|e| e.into_inner()), a, b)
    }

    /// Bytes held of the archive.
    pub fn held(&self) -> u64 {
        self.have
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
            .map(|(a, b)| b - a)
            .sum()
    }

    /// Keep `bytes` fetched at `at`: written, then journaled, then usable.
    pub fn write(&self, at: u64, bytes: &[u8]) -> std::io::Result<()> {
        let end = at + bytes.len() as u64;
        if end > self.len {
            return Err(std::io::Error::other("write past the archive's end"));
        }
        self.data.write_all_at(bytes, at)?;
        let mut rec = [0u8; 16];
        rec[..8].copy_from_slice(&at.to_le_bytes());
        rec[8..].copy_from_slice(&end.to_le_bytes());
        self.journal
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .write_all(&rec)?;
        insert(
            &mut self.have.lock().unwrap_or_else(|e| e.into_inner()),
            at,
            end,
        );
        Ok(())
    }

    pub fn read(&self, buf: &mut [u8], at: u64) -> std::io::Result<()> {
        self.data.read_exact_at(buf, at)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_sets_merge_and_tell_the_gaps() {
        let mut s = BTreeMap::new();
        insert(&mut s, 10, 20);
        insert(&mut s, 30, 40);
        assert_eq!(missing(&s, 0, 50), [(0, 10), (20, 30), (40, 50)]);
        assert_eq!(missing(&s, 12, 18), []);
        assert_eq!(missing(&s, 15, 35), [(20, 30)]);
        insert(&mut s, 20, 30);
        assert_eq!(s.into_iter().collect::<Vec<_>>(), [(10, 40)]);
        let mut s = BTreeMap::new();
        insert(&mut s, 5, 6);
        insert(&mut s, 0, 100);
        insert(&mut s, 100, 101);
        assert_eq!(s.into_iter().collect::<Vec<_>>(), [(0, 101)]);
    }

    #[test]
    fn a_reopened_cache_has_what_was_written_and_drops_a_torn_record() {
        let dir = crate::testing::tempdir().unwrap();
        {
            let c = Cache::open(dir.path(), "k", 1000, "about").unwrap();
            c.write(100, &[7u8; 50]).unwrap();
            assert!(
                Cache::open(dir.path(), "k", 1000, "about").is_err(),
                "locked"
            );
        }
        // A record cut by a kill: 8 of its 16 bytes.
        let j = dir.path().join("k/have");
        let mut b = std::fs::read(&j).unwrap();
        b.extend_from_slice(&500u64.to_le_bytes());
        std::fs::write(&j, b).unwrap();
        let c = Cache::open(dir.path(), "k", 1000, "about").unwrap();
        assert_eq!(c.missing(0, 1000), [(0, 100), (150, 1000)]);
        let mut got = [0u8; 50];
        c.read(&mut got, 100).unwrap();
        assert_eq!(got, [7u8; 50]);
    }
}
