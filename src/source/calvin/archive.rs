//! The zip container of an npz, read with as few system calls as the job allows: one `pread` of
//! the file's tail (end-of-central-directory record, zip64 records and the central directory of a
//! CALVIN frame fit in 4 KiB), then one `pread` per run of wanted members that lie close together.
//! A state-only job costs open + fstat + 2 reads + close per frame; a generic zip reader seeks and
//! refills a buffer for every record (25+ calls a frame, measured in docs/BENCHMARKS.md).
//!
//! Every size comes from the file, so each is checked against the file's length and the caller's
//! per-member limit before anything is allocated. DEFLATE (numpy's `savez_compressed`) and STORED
//! (`savez`) members, CRC-32 verified. Whole members are inflated by libdeflate; npy headers alone
//! (`validate --headers-only`) by flate2's streaming zlib-rs, which can stop after a few bytes.

use std::path::Path;
use std::sync::Arc;

use flate2::{Decompress, FlushDecompress};

use crate::error::{Error, Result};

use crate::source::zipfmt::{
    self, u16_at, u32_at, EndRecord, Extent, ReadAt, CENTRAL_SIG, EOCD_SEARCH, LOCAL_SIG,
};
const LOCAL_FIXED: usize = zipfmt::LOCAL_FIXED as usize;
/// A CALVIN npz has 10 members; anything with this many is not an npz we read.
const MAX_ENTRIES: u64 = 1024;
/// First tail read; CALVIN's central directory is about 1 KiB.
const TAIL: u64 = 4096;
/// Wanted members closer than this are fetched by one read (the gap is read and dropped).
const COALESCE_GAP: u64 = 64 * 1024;
/// Local header guess: fixed part, name, and numpy's 20-byte zip64 extra field.
const LOCAL_GUESS: u64 = 128;

#[derive(Debug, Clone)]
pub struct Entry {
    pub name: String,
    method: u16,
    crc: u32,
    compressed: u64,
    pub size: u64,
    local_offset: u64,
    /// The raw name's length and CRC-32: the local header must name the same member.
    name_len: u16,
    name_crc: u32,
}

pub struct Archive {
    src: Bytes,
    len: u64,
    pub entries: Vec<Entry>,
}

/// Where an npz's bytes are: a file of its own, a STORED member of an outer zip (a window of
/// that file, shared between threads: `pread` needs no lock), or memory (an inflated member).
pub enum Bytes {
    File { file: Arc<dyn ReadAt>, base: u64 },
    Mem(Vec<u8>),
}

/// A zip problem, phrased for the user (the caller adds the file name).
type ZResult<T> = std::result::Result<T, String>;

impl Archive {
    /// Open and read the central directory. Errors name `path`.
    pub fn open(path: &Path) -> Result<Archive> {
        let (file, len) = crate::fsx::open_input_sized(path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => Error::new(path, "missing frame file"),
            _ => Error::new(path, format!("cannot open: {e}")),
        })?;
        Archive::over(
            Bytes::File {
                file: Arc::new(file),
                base: 0,
            },
            len,
        )
        .map_err(|e| Error::new(path, e))
    }

    /// An npz in `src` of `len` bytes; the error is the user's message without a file name.
    pub fn over(src: Bytes, len: u64) -> ZResult<Archive> {
        let mut a = Archive {
            src,
            len,
            entries: Vec::new(),
        };
        a.entries = a
            .central_directory()
            .map_err(|e| format!("not a readable npz (zip): {e}"))?;
        Ok(a)
    }

    fn read_at(&self, offset: u64, n: u64) -> ZResult<Vec<u8>> {
        if offset.checked_add(n).is_none_or(|end| end > self.len) {
            return Err(format!(
                "record at {offset} (+{n} bytes) runs past the end of the {}-byte file",
                self.len
            ));
        }
        match &self.src {
            Bytes::File { file, base } => {
                let mut buf = vec![0u8; n as usize];
                file.read_exact_at(&mut buf, base + offset)
                    .map_err(|e| format!("read failed: {e}"))?;
                Ok(buf)
            }
            Bytes::Mem(m) => Ok(m[offset as usize..(offset + n) as usize].to_vec()),
        }
    }

    /// As `read_at`, but an npz in memory (a release zip's member, inflated) lends its bytes
    /// instead of copying them (~245 KB a frame).
    fn span_at(&self, offset: u64, n: u64) -> ZResult<std::borrow::Cow<'_, [u8]>> {
        match &self.src {
            Bytes::Mem(m)
                if offset
                    .checked_add(n)
                    .is_some_and(|end| end <= self.len.min(m.len() as u64)) =>
            {
                Ok(std::borrow::Cow::Borrowed(
                    &m[offset as usize..(offset + n) as usize],
                ))
            }
            _ => self.read_at(offset, n).map(std::borrow::Cow::Owned),
        }
    }

    fn central_directory(&self) -> ZResult<Vec<Entry>> {
        if self.len < 22 {
            return Err(format!("{} bytes, too short for a zip", self.len));
        }
        // numpy writes no archive comment, so the EOCD is the last 22 bytes; a commented zip
        // (or one with bytes appended) needs up to 64 KiB more, read only then.
        let far_start = self.len - EOCD_SEARCH.min(self.len);
        let mut tail_start_used = self.len - TAIL.min(self.len);
        let mut tail = self.read_at(tail_start_used, self.len - tail_start_used)?;
        let mut at = zipfmt::find_end(&tail, tail_start_used);
        if at.is_none() && far_start < tail_start_used {
            tail_start_used = far_start;
            tail = self.read_at(far_start, self.len - far_start)?;
            at = zipfmt::find_end(&tail, tail_start_used);
        }
        let e = at.ok_or("no end-of-central-directory record (truncated?)")?;
        let EndRecord {
            entries: count,
            cd_offset,
            cd_size,
            ..
        } = EndRecord::parse(&tail, tail_start_used, e, self.len, |o, n| {
            self.read_at(o, n)
        })?;
        if count > MAX_ENTRIES {
            return Err(format!("{count} members claimed (an npz has a few)"));
        }
        if cd_offset.checked_add(cd_size).is_none_or(|x| x > self.len) || cd_size > 1 << 20 {
            return Err("central directory outside the file".into());
        }
        // Usually inside the tail already read.
        let cd = if cd_offset >= tail_start_used {
            let s = (cd_offset - tail_start_used) as usize;
            tail[s..s + cd_size as usize].to_vec()
        } else {
            self.read_at(cd_offset, cd_size)?
        };
        let mut entries = Vec::with_capacity(count as usize);
        let mut extents = Vec::with_capacity(count as usize);
        let mut p = 0usize;
        for _ in 0..count {
            if p + 46 > cd.len() || u32_at(&cd, p) != CENTRAL_SIG {
                return Err("corrupt central directory".into());
            }
            let (n, x, c) = (
                u16_at(&cd, p + 28) as usize,
                u16_at(&cd, p + 30) as usize,
                u16_at(&cd, p + 32) as usize,
            );
            if p + 46 + n + x + c > cd.len() {
                return Err("corrupt central directory".into());
            }
            let mut ent = Entry {
                name: String::from_utf8_lossy(&cd[p + 46..p + 46 + n]).into_owned(),
                method: u16_at(&cd, p + 10),
                crc: u32_at(&cd, p + 16),
                compressed: u32_at(&cd, p + 20) as u64,
                size: u32_at(&cd, p + 24) as u64,
                local_offset: u32_at(&cd, p + 42) as u64,
                name_len: n as u16,
                name_crc: crc32fast::hash(&cd[p + 46..p + 46 + n]),
            };
            zipfmt::zip64_extra(
                &cd[p + 46 + n..p + 46 + n + x],
                &mut ent.size,
                &mut ent.compressed,
                Some(&mut ent.local_offset),
            )
            .map_err(|m| format!("{}: {m}", ent.name))?;
            // Checked here, so that offset arithmetic later cannot overflow or leave the file.
            if ent.local_offset + LOCAL_FIXED as u64 > self.len || ent.compressed > self.len {
                return Err(format!("{}: member outside the file", ent.name));
            }
            if u16_at(&cd, p + 8) & 1 != 0 {
                return Err(format!("{}: encrypted member", ent.name));
            }
            extents.push(Extent {
                local: ent.local_offset,
                name_len: n as u64,
                compressed: ent.compressed,
            });
            entries.push(ent);
            p += 46 + n + x + c;
        }
        zipfmt::check_extents(&extents, cd_offset, |i| entries[i].name.clone())?;
        Ok(entries)
    }

    /// The member `<key>.npy`, found without building its name. Of two members with one name
    /// the last in the central directory, as numpy (Python's `zipfile`) reads it.
    pub fn npy_entry(&self, key: &str) -> Option<&Entry> {
        self.entries.iter().rev().find(|e| {
            e.name.len() == key.len() + 4 && e.name.starts_with(key) && e.name.ends_with(".npy")
        })
    }

    /// Names that appear more than once in the central directory (a zip made by appending, or a
    /// hostile one): numpy reads the last copy, and so do we; `validate` reports them.
    pub fn duplicate_names(&self) -> Vec<&str> {
        let mut seen = std::collections::HashSet::new();
        let mut dups = Vec::new();
        for e in &self.entries {
            if !seen.insert(e.name.as_str()) && !dups.contains(&e.name.as_str()) {
                dups.push(e.name.as_str());
            }
        }
        dups
    }

    /// Inflate the named members, each refused above its `limit` (before allocating). Members
    /// near each other are fetched by one read. Results in the order asked.
    pub fn read_members(&self, wanted: &[(&Entry, u64)]) -> ZResult<Vec<Vec<u8>>> {
        for (e, limit) in wanted {
            if e.size > *limit {
                return Err(format!(
                    "{}: {} bytes, more than a CALVIN {} can hold ({limit})",
                    e.name,
                    e.size,
                    e.name.trim_end_matches(".npy")
                ));
            }
            if e.compressed > self.len {
                return Err(format!("{}: compressed size beyond the file", e.name));
            }
        }
        let mut order: Vec<usize> = (0..wanted.len()).collect();
        order.sort_by_key(|&i| wanted[i].0.local_offset);
        let mut out: Vec<Vec<u8>> = vec![Vec::new(); wanted.len()];
        let mut k = 0;
        while k < order.len() {
            // One span: members whose local records follow each other within COALESCE_GAP.
            let lo = wanted[order[k]].0.local_offset;
            let mut hi = self.record_end_guess(wanted[order[k]].0);
            let mut j = k + 1;
            while j < order.len() {
                let e = wanted[order[j]].0;
                if e.local_offset > hi + COALESCE_GAP {
                    break;
                }
                hi = hi.max(self.record_end_guess(e));
                j += 1;
            }
            let span = self.span_at(lo, hi - lo)?;
            for &i in &order[k..j] {
                let e = wanted[i].0;
                out[i] = self.member_from_span(e, &span, lo)?;
            }
            k = j;
        }
        Ok(out)
    }

    /// End of a member's local record if its local header is no longer than LOCAL_GUESS.
    fn record_end_guess(&self, e: &Entry) -> u64 {
        (e.local_offset + LOCAL_GUESS + e.compressed).min(self.len)
    }

    fn member_from_span(&self, e: &Entry, span: &[u8], span_at: u64) -> ZResult<Vec<u8>> {
        let s = (e.local_offset - span_at) as usize;
        if s + LOCAL_FIXED > span.len() || u32_at(span, s) != LOCAL_SIG {
            return Err(format!("{}: bad local header", e.name));
        }
        self.check_local_name(e, &span[s..])?;
        let hdr = LOCAL_FIXED + u16_at(span, s + 26) as usize + u16_at(span, s + 28) as usize;
        let data_at = e.local_offset + hdr as u64;
        let owned;
        let data: &[u8] = if s + hdr + e.compressed as usize <= span.len() {
            &span[s + hdr..s + hdr + e.compressed as usize]
        } else {
            // A local header longer than guessed: fetch this member alone.
            owned = self.read_at(data_at, e.compressed)?;
            &owned
        };
        let bytes = match e.method {
            0 => {
                if e.compressed != e.size {
                    return Err(format!("{}: stored member with two sizes", e.name));
                }
                data.to_vec()
            }
            8 => inflate(data, e.size).map_err(|m| format!("{}: corrupt data: {m}", e.name))?,
            m => {
                return Err(format!(
                    "{}: compression method {m} (npz uses DEFLATE)",
                    e.name
                ))
            }
        };
        if crc32fast::hash(&bytes) != e.crc {
            return Err(format!("{}: corrupt data: CRC-32 mismatch", e.name));
        }
        Ok(bytes)
    }

    /// The first `want` bytes of a member (an npy header), inflating only what they need.
    pub fn member_prefix(&self, e: &Entry, want: usize) -> ZResult<Vec<u8>> {
        let take = e.compressed.min(want as u64 * 2 + 1024);
        let raw = self.read_at(e.local_offset, LOCAL_GUESS.min(self.len - e.local_offset))?;
        if raw.len() < LOCAL_FIXED || u32_at(&raw, 0) != LOCAL_SIG {
            return Err(format!("{}: bad local header", e.name));
        }
        self.check_local_name(e, &raw)?;
        let hdr = LOCAL_FIXED + u16_at(&raw, 26) as usize + u16_at(&raw, 28) as usize;
        let data = self.read_at(e.local_offset + hdr as u64, take)?;
        let want = want.min(e.size as usize);
        match e.method {
            0 => Ok(data[..want.min(data.len())].to_vec()),
            8 => {
                let mut out = Vec::with_capacity(want);
                let mut d = Decompress::new(false);
                d.decompress_vec(&data, &mut out, FlushDecompress::Sync)
                    .map_err(|m| format!("{}: corrupt data: {m}", e.name))?;
                Ok(out)
            }
            m => Err(format!(
                "{}: compression method {m} (npz uses DEFLATE)",
                e.name
            )),
        }
    }
}

/// One member as it is stored: its compressed bytes untouched, with what its central-directory
/// record says of them (`--to calvin` copies members without inflating them).
#[derive(Debug, Clone)]
pub struct RawMember {
    pub name: String,
    /// 0 STORED, 8 DEFLATED.
    pub method: u16,
    pub crc: u32,
    pub size: u64,
    pub data: Vec<u8>,
}

impl Archive {
    /// The named entries' stored bytes (not inflated, so not CRC-checked: the CRC goes along),
    /// results in the order asked; members near each other are fetched by one read.
    pub fn raw_members(&self, wanted: &[&Entry]) -> ZResult<Vec<RawMember>> {
        let mut order: Vec<usize> = (0..wanted.len()).collect();
        order.sort_by_key(|&i| wanted[i].local_offset);
        let mut out: Vec<Option<RawMember>> = vec![None; wanted.len()];
        let mut k = 0;
        while k < order.len() {
            let lo = wanted[order[k]].local_offset;
            let mut hi = self.record_end_guess(wanted[order[k]]);
            let mut j = k + 1;
            while j < order.len() && wanted[order[j]].local_offset <= hi + COALESCE_GAP {
                hi = hi.max(self.record_end_guess(wanted[order[j]]));
                j += 1;
            }
            let span = self.span_at(lo, hi - lo)?;
            for &i in &order[k..j] {
                let e = wanted[i];
                let s = (e.local_offset - lo) as usize;
                if s + LOCAL_FIXED > span.len() || u32_at(&span, s) != LOCAL_SIG {
                    return Err(format!("{}: bad local header", e.name));
                }
                self.check_local_name(e, &span[s..])?;
                if !matches!(e.method, 0 | 8) {
                    return Err(format!(
                        "{}: compression method {} (npz uses DEFLATE)",
                        e.name, e.method
                    ));
                }
                if e.method == 0 && e.compressed != e.size {
                    return Err(format!("{}: stored member with two sizes", e.name));
                }
                let hdr =
                    LOCAL_FIXED + u16_at(&span, s + 26) as usize + u16_at(&span, s + 28) as usize;
                let data = if s + hdr + e.compressed as usize <= span.len() {
                    span[s + hdr..s + hdr + e.compressed as usize].to_vec()
                } else {
                    self.read_at(e.local_offset + hdr as u64, e.compressed)?
                };
                out[i] = Some(RawMember {
                    name: e.name.clone(),
                    method: e.method,
                    crc: e.crc,
                    size: e.size,
                    data,
                });
            }
            k = j;
        }
        Ok(out
            .into_iter()
            .map(|m| m.expect("every member read"))
            .collect())
    }
}

impl Archive {
    /// The local header (`local`: its bytes from the signature on, as many as were read) names
    /// the member the central directory described, as Python's `zipfile` demands.
    fn check_local_name(&self, e: &Entry, local: &[u8]) -> ZResult<()> {
        let n = u16_at(local, 26) as usize;
        let fetched;
        let name = if LOCAL_FIXED + n <= local.len() {
            &local[LOCAL_FIXED..LOCAL_FIXED + n]
        } else {
            fetched = self.read_at(e.local_offset + LOCAL_FIXED as u64, n as u64)?;
            &fetched
        };
        if n != e.name_len as usize || crc32fast::hash(name) != e.name_crc {
            return Err(format!(
                "{}: its local header names {:?} (the central directory and the local header differ)",
                e.name,
                String::from_utf8_lossy(name)
            ));
        }
        Ok(())
    }
}

/// libdeflate's decompressor (~32 KiB of tables), made once per thread; null only if that
/// allocation failed.
struct Inflater(*mut libdeflate_sys::libdeflate_decompressor);

impl Drop for Inflater {
    fn drop(&mut self) {
        if !self.0.is_null() {
            // SAFETY: allocated by libdeflate_alloc_decompressor, freed once, here.
            unsafe { libdeflate_sys::libdeflate_free_decompressor(self.0) }
        }
    }
}

thread_local! {
    // SAFETY: libdeflate_alloc_decompressor has no preconditions (null on failure, checked).
    static INFLATER: Inflater = Inflater(unsafe { libdeflate_sys::libdeflate_alloc_decompressor() });
}

/// Raw DEFLATE of a whole member into exactly `size` bytes (the central directory's claim,
/// already bounded): libdeflate decodes a buffer whole, ~30% less CPU than a streaming zlib
/// (docs/BENCHMARKS.md), and refuses output beyond the buffer.
///
/// The output buffer is not zeroed first: libdeflate only writes it, and the length is set to
/// what it wrote. (Through libdeflater's safe API the buffer had to be initialised: a memset
/// of every inflated byte, 6% of a full convert's instructions.)
pub(crate) fn inflate(data: &[u8], size: u64) -> std::result::Result<Vec<u8>, String> {
    use libdeflate_sys as ld;
    const OK: ld::libdeflate_result = ld::libdeflate_result_LIBDEFLATE_SUCCESS;
    const FULL: ld::libdeflate_result = ld::libdeflate_result_LIBDEFLATE_INSUFFICIENT_SPACE;
    let avail = usize::try_from(size).map_err(|_| format!("{size} bytes claimed"))?;
    let mut out: Vec<u8> = Vec::with_capacity(avail);
    let mut n = 0usize;
    let r = INFLATER.with(|d| {
        if d.0.is_null() {
            return None;
        }
        // SAFETY: `data` is readable for its length; `out` has `avail` bytes of capacity, which
        // libdeflate writes (never reads), at most `avail` of them, reporting how many in `n`;
        // the decompressor is this thread's own, used by one call at a time.
        Some(unsafe {
            ld::libdeflate_deflate_decompress(
                d.0,
                data.as_ptr().cast(),
                data.len(),
                out.as_mut_ptr().cast(),
                avail,
                &mut n,
            )
        })
    });
    match r {
        None => Err("out of memory for the inflater".to_string()),
        Some(OK) if n <= avail => {
            // SAFETY: libdeflate wrote the first `n` bytes (n <= capacity).
            unsafe { out.set_len(n) };
            if n != avail {
                return Err(format!("inflated {n} of {size} bytes"));
            }
            Ok(out)
        }
        Some(FULL) => Err(format!("inflates to more than the {size} bytes claimed")),
        Some(_) => Err("invalid DEFLATE stream".to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::source::zipfmt::EOCD_SIG;

    /// A numpy-written frame from the fixtures, patched by `f`, opened from a temp file.
    fn open_patched(f: impl FnOnce(&mut Vec<u8>)) -> Result<Archive> {
        let src = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("fixtures/mini_D/training/episode_0000070.npz");
        let mut bytes = std::fs::read(src).unwrap();
        f(&mut bytes);
        let dir = crate::testing::tempdir().unwrap();
        let p = dir.path().join("episode_0000070.npz");
        std::fs::write(&p, &bytes).unwrap();
        Archive::open(&p)
    }

    fn central(bytes: &[u8]) -> usize {
        let e = bytes.len() - 22;
        assert_eq!(u32_at(bytes, e), EOCD_SIG, "numpy writes no comment");
        u32_at(bytes, e + 16) as usize
    }

    /// Overwrite the little-endian u32 at `at` of the first central-directory entry.
    fn patch_central(at: usize, v: u32) -> Result<Archive> {
        open_patched(|b| {
            let c = central(b) + at;
            b[c..c + 4].copy_from_slice(&v.to_le_bytes());
        })
    }

    fn all_members(a: &Archive) -> std::result::Result<Vec<Vec<u8>>, String> {
        let wanted: Vec<_> = a.entries.iter().map(|e| (e, 1 << 20)).collect();
        a.read_members(&wanted)
    }

    #[test]
    fn reads_numpy_members_with_their_crc() {
        let a = open_patched(|_| ()).unwrap();
        let names: Vec<_> = a.entries.iter().map(|e| e.name.as_str()).collect();
        assert_eq!(
            &names[..4],
            [
                "actions.npy",
                "rel_actions.npy",
                "robot_obs.npy",
                "scene_obs.npy"
            ]
        );
        let bufs = all_members(&a).unwrap();
        for (e, b) in a.entries.iter().zip(&bufs) {
            assert_eq!(b.len() as u64, e.size);
            assert_eq!(&b[..6], b"\x93NUMPY", "{}", e.name);
        }
    }

    #[test]
    fn lying_offsets_and_sizes_are_errors_not_panics() {
        // local header offset of the first entry far beyond the file
        let e = patch_central(42, 0xFFFF_FFF0);
        assert!(e.is_err_and(|e| e.detail.contains("outside the file")));
        // compressed size larger than the file
        let e = patch_central(20, 0x7FFF_FFF0);
        assert!(e.is_err_and(|e| e.detail.contains("outside the file")));
        // a claimed uncompressed size of 4 GiB: refused against the limit before allocating
        let a = patch_central(24, 0xFFFF_FFF0).unwrap();
        let err = all_members(&a).unwrap_err();
        assert!(err.contains("more than a CALVIN actions can hold"), "{err}");
        // a size that is smaller than the data: the inflater stops, it does not overrun
        let a = patch_central(24, 10).unwrap();
        let err = all_members(&a).unwrap_err();
        assert!(err.contains("actions.npy: corrupt data"), "{err}");
        // central directory claimed beyond the end, and a count no npz has
        let e = open_patched(|b| {
            let n = b.len();
            b[n - 6..n - 2].copy_from_slice(&0xFFFF_FF00u32.to_le_bytes());
        });
        assert!(e.is_err());
        let e = open_patched(|b| {
            let n = b.len();
            b[n - 12..n - 10].copy_from_slice(&0xFFFEu16.to_le_bytes());
        });
        assert!(e.is_err());
        // the last bytes cut off: no end record
        let e = open_patched(|b| b.truncate(b.len() - 5));
        assert!(e.is_err_and(|e| e.detail.contains("end-of-central-directory")));
    }
}
