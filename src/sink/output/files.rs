//! The files of a tree, listed and hashed.

use std::io::Read;
use std::path::Path;

use crate::error::{IoContext, Result};

/// Regular files below `dir` (or `dir` itself), relative to `base`, sorted.
pub(super) fn walk(base: &Path, dir: &Path) -> Result<Vec<String>> {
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

/// xxh3-64 of a file's bytes, as 16 hex digits (shard manifests; `merge` checks them).
pub fn content_hash(p: &Path) -> Result<String> {
    use std::hash::Hasher;
    let mut f = crate::fsx::open_input(p).at(p)?;
    let mut h = twox_hash::XxHash3_64::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).at(p)?;
        if n == 0 {
            break;
        }
        h.write(&buf[..n]);
    }
    Ok(format!("{:016x}", h.finish()))
}

/// Files below `dir`, relative to `base` (a manifest's list).
pub fn files_below(base: &Path, dir: &Path) -> Result<Vec<String>> {
    walk(base, dir)
}
