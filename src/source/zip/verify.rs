//! `verify`: an archive against its published SHA-256, and its structure (central directory,
//! every member's CRC-32). The digest reads the file front to back while the members are
//! checked on the other cores; both read through the page cache, so the file is read about once.

use std::io::Read;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

use sha2::{Digest, Sha256};

use super::{stream::hex, Zip};
use crate::error::{Error, Result};

/// What one archive's checks found.
pub struct Verdict {
    pub sha256: String,
    pub bytes: u64,
    pub members: usize,
    /// The central directory's end record was missing: where the archive ends.
    pub truncated: Option<String>,
    /// (member, problem) for every member that did not read back.
    pub bad: Vec<(String, String)>,
}

/// The SHA-256 of a file, `done` told of every 8 MiB.
pub fn sha256_file(path: &Path, done: &(dyn Fn(u64) + Sync)) -> Result<String> {
    let mut f = crate::fsx::open_input(path).map_err(|e| Error::new(path, e.to_string()))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 8 << 20];
    loop {
        crate::cancel::check()?;
        let n = match f.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(Error::new(path, format!("read failed: {e}"))),
        };
        h.update(&buf[..n]);
        done(n as u64);
    }
    Ok(hex(&h.finalize()))
}

/// Hash and check `path`; `bar` counts bytes (twice the file: the digest and the members).
pub fn verify(path: &Path, bar: &indicatif::ProgressBar) -> Result<Verdict> {
    let zip = Zip::open(path)?;
    let seen = AtomicU64::new(0);
    let tick = |n: u64| {
        let t = seen.fetch_add(n, Ordering::Relaxed) + n;
        bar.set_position(t);
    };
    let (digest, bad) = std::thread::scope(|sc| {
        let h = sc.spawn(|| sha256_file(path, &tick));
        let bad = zip.check_members(&tick);
        (h.join(), bad)
    });
    let sha256 = digest.unwrap_or_else(|_| Err(Error::new(path, "the hashing thread failed")))?;
    crate::cancel::check()?;
    Ok(Verdict {
        sha256,
        bytes: zip.len,
        members: zip.members.len(),
        truncated: zip.truncated.as_ref().map(|t| t.detail.clone()),
        bad,
    })
}

/// Digests listed in a `sha256sum.txt` (`HEX  name` or `HEX *name`), by file name.
pub fn read_sums(path: &Path) -> Result<Vec<(String, String)>> {
    let text = crate::fsx::read_input_text(path).map_err(|e| Error::new(path, e.to_string()))?;
    let mut out: Vec<(String, String)> = Vec::new();
    let mut lines: Vec<usize> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let (hexd, name) = line
            .split_once(char::is_whitespace)
            .map(|(h, n)| (h, n.trim_start().trim_start_matches('*')))
            .ok_or_else(|| Error::new(path, format!("line {}: not `SHA256  FILE`", i + 1)))?;
        if hexd.len() != 64 || !hexd.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(Error::new(
                path,
                format!("line {}: {hexd:?} is not a SHA-256", i + 1),
            ));
        }
        let file = Path::new(name)
            .file_name()
            .map_or(name.to_string(), |f| f.to_string_lossy().into_owned());
        let hexd = hexd.to_lowercase();
        // Two digests for one archive: whichever came first would decide the verdict.
        if let Some((at, (_, other))) = out
            .iter()
            .zip(&lines)
            .map(|(e, l)| (l, e))
            .find(|(_, (f, h))| *f == file && *h != hexd)
        {
            return Err(Error::new(
                path,
                format!(
                    "lines {at} and {} give {file} two digests ({other} and {hexd}): which one is right cannot be told; fix the file",
                    i + 1
                ),
            ));
        }
        out.push((file, hexd));
        lines.push(i + 1);
    }
    Ok(out)
}
