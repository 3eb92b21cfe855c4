//! CALVIN's release archives (`task_D_D.zip`, `task_ABC_D.zip`, ...) read in place: no
//! extraction, no temporary copy.
//!
//! - [`Zip::open`]: the central directory (zip64 records as Info-ZIP and Python write them) read
//!   in bounded chunks into an [`Index`] (40 bytes a member: ABC's ~1.9 M members in ~76 MB);
//!   without one (a truncated or still-downloading file), the local headers are scanned
//!   ([`scan`]) and every complete member is used, the end recorded as a [`Truncation`].
//! - A frame is read from its member's bytes: a STORED member as a window of the archive (only
//!   the inner members a command needs are read), a DEFLATED one inflated once into memory.
//! - `stream` (DATASET `-`) reads an archive from a pipe with the same scanner.
//!
//! Every size and offset comes from the file: each is checked against the file's length and a
//! per-member limit before anything is allocated. Member names are never used as output paths.

pub mod central;
pub mod scan;
pub mod stream;
pub mod verify;

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::source::calvin::archive::{self, Archive, Bytes};
use crate::source::calvin::npz;
use crate::source::ReadOptions;

pub(crate) use crate::source::zipfmt::{
    u16_at, u32_at, u64_at, ReadAt, ZResult, CENTRAL_SIG, DESCRIPTOR_SIG, EOCD_SIG, LOCAL_FIXED,
    LOCAL_SIG, ZIP64_EOCD_SIG,
};

use crate::source::zipfmt::{FRAME_LIMIT, SIDE_LIMIT};

/// One member as the central directory (or its local header) describes it.
#[derive(Debug, Clone, Copy)]
pub struct Member {
    /// Offset of the local header.
    pub local: u64,
    pub compressed: u64,
    pub size: u64,
    pub crc: u32,
    /// 0 STORED, 8 DEFLATED; [`ENCRYPTED`] for an encrypted member (never read).
    pub method: u16,
    /// The name's length and CRC-32, as the central directory has it: the local header must
    /// name the same member (Python's `zipfile` refuses one that does not).
    pub name_len: u16,
    pub name_crc: u32,
}

pub const ENCRYPTED: u16 = u16::MAX;
/// Bytes of a local header's extra field fetched with it before it is read (numpy's zip64 field
/// is 20, Info-ZIP's timestamps and ids 28).
pub const LOCAL_EXTRA_GUESS: u64 = 64;
/// `--state-prefix`: at most this much of a frame's npz is inflated from its prefix.
const PREFIX_OUT: u64 = 256 << 10;

/// The four state members (in [`npz::STATE`] order), inflated and CRC-checked, from the first
/// bytes of an npz: its local headers walked from byte 0 until all four were read. `None` when
/// the bytes end first (or are not an npz's members): the caller reads the whole npz. Of two
/// copies of a member within the bytes the later is kept, as numpy reads it.
pub fn state_members(npz_prefix: &[u8]) -> Option<Vec<Vec<u8>>> {
    let mut s = scan::Scanner::new(scan::Pipe(std::io::BufReader::new(npz_prefix)));
    let mut got: Vec<Option<Vec<u8>>> = vec![None; npz::STATE.len()];
    while got.iter().any(Option::is_none) {
        let Ok(Ok(mut h)) = s.next_header() else {
            return None;
        };
        let key = npz::STATE
            .iter()
            .position(|k| h.name.strip_suffix(".npy") == Some(k.name));
        let want = match key {
            Some(k) => scan::Want::Data(npz::STATE[k].byte_limit()),
            None => scan::Want::Skip,
        };
        match (s.data(&mut h, want), key) {
            (Ok(Some(Ok(bytes))), Some(k)) => got[k] = Some(bytes),
            (Ok(Some(Ok(_))), None) => {}
            _ => return None,
        }
    }
    got.into_iter().collect()
}

/// Where a truncated archive ends and what that means.
#[derive(Debug, Clone)]
pub struct Truncation {
    /// Bytes of the archive that hold complete members (the scan stopped here).
    pub at: u64,
    /// Bytes the file (or stream) has.
    pub len: u64,
    pub detail: String,
}

/// Member names, compactly: frames as (frame id, member) per folder, other files by name.
#[derive(Debug, Default)]
pub struct Index {
    pub dirs: Vec<String>,
    dir_ids: HashMap<String, u32>,
    frames: Vec<Vec<(u32, u32)>>,
    files: BTreeMap<String, u32>,
    /// Names refused as paths (absolute, `..`, NUL): never CALVIN's, never looked up.
    pub refused_names: u64,
    /// Heap bytes held, counted as members are added (a stream bounds it).
    bytes: u64,
}

impl Index {
    fn dir_id(&mut self, dir: &str) -> u32 {
        if let Some(&i) = self.dir_ids.get(dir) {
            return i;
        }
        // Parents too, so that a folder holding only folders is listed.
        if let Some((parent, _)) = dir.rsplit_once('/') {
            self.dir_id(parent);
        }
        let i = self.dirs.len() as u32;
        // The name twice (list and map) and the per-folder vectors.
        self.bytes += 2 * dir.len() as u64 + 96;
        self.dirs.push(dir.to_string());
        self.dir_ids.insert(dir.to_string(), i);
        self.frames.push(Vec::new());
        i
    }

    /// Record member `m` under `name`; a later member of the same name replaces it (as
    /// Python's `zipfile` and `unzip` read a zip made by appending).
    pub fn add(&mut self, name: &str, m: u32) {
        let bad = name.starts_with('/')
            || name.contains('\0')
            || name.contains('\\')
            || name.split('/').any(|c| c == ".." || c == ".");
        if bad || name.is_empty() {
            self.refused_names += 1;
            return;
        }
        let name = name.trim_end_matches('/');
        let (dir, file) = name.rsplit_once('/').unwrap_or(("", name));
        if !dir.is_empty() {
            self.dir_id(dir);
        }
        let frame = npz::frame_id(file).filter(|&f| f <= u32::MAX as u64);
        match frame {
            Some(f) => {
                let d = self.dir_id(dir) as usize;
                self.frames[d].push((f as u32, m));
                self.bytes += 8;
            }
            None => {
                self.bytes += name.len() as u64 + 64;
                self.files.insert(name.to_string(), m);
            }
        }
    }

    /// Sort each folder's frames; of two members for one frame the later one stays.
    pub fn finish(&mut self) {
        for v in &mut self.frames {
            v.sort_by_key(|&(f, m)| (f, std::cmp::Reverse(m)));
            v.dedup_by_key(|&mut (f, _)| f);
        }
    }

    /// Heap bytes held so far (as counted while adding; a stream's bound).
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    pub fn file(&self, name: &str) -> Option<u32> {
        self.files.get(name).copied()
    }

    pub fn is_dir(&self, name: &str) -> bool {
        name.is_empty() || self.dir_ids.contains_key(name)
    }

    /// Frames of folder `dir`, sorted: (frame id, member).
    pub fn frames(&self, dir: &str) -> &[(u32, u32)] {
        self.dir_ids
            .get(dir)
            .map_or(&[], |&i| self.frames[i as usize].as_slice())
    }

    pub fn frame(&self, dir: &str, frame: u64) -> Option<u32> {
        let v = self.frames(dir);
        let f = u32::try_from(frame).ok()?;
        v.binary_search_by_key(&f, |&(x, _)| x).ok().map(|i| v[i].1)
    }

    /// Files and folders directly inside `dir` (not frames), as (name, is_folder).
    pub fn children(&self, dir: &str) -> Vec<(String, bool)> {
        let prefix = if dir.is_empty() {
            String::new()
        } else {
            format!("{dir}/")
        };
        let mut out: Vec<(String, bool)> = self
            .dirs
            .iter()
            .filter_map(|d| d.strip_prefix(&prefix))
            .filter(|rest| !rest.is_empty() && !rest.contains('/'))
            .map(|n| (n.to_string(), true))
            .collect();
        out.extend(
            self.files
                .range(prefix.clone()..)
                .take_while(|(k, _)| k.starts_with(&prefix))
                .filter_map(|(k, _)| k.strip_prefix(&prefix))
                .filter(|rest| !rest.contains('/'))
                .map(|n| (n.to_string(), false)),
        );
        out
    }

    /// Folders that hold frames, with how many.
    pub fn frame_dirs(&self) -> Vec<(&str, usize)> {
        self.dirs
            .iter()
            .zip(&self.frames)
            .filter(|(_, f)| !f.is_empty())
            .map(|(d, f)| (d.as_str(), f.len()))
            .collect()
    }

    /// Every file name (not frames): what `info` and error messages list.
    pub fn file_names(&self) -> impl Iterator<Item = &str> {
        self.files.keys().map(String::as_str)
    }

    /// Approximate heap bytes of the index (stated by `info`).
    pub fn heap_bytes(&self) -> u64 {
        let frames: usize = self.frames.iter().map(|v| v.capacity() * 8).sum();
        let files: usize = self.files.keys().map(|k| k.len() + 48).sum();
        (frames + files) as u64
    }
}

/// An archive opened for random access.
pub struct Zip {
    pub path: PathBuf,
    file: Arc<dyn ReadAt>,
    pub len: u64,
    /// Read over HTTP (`source::http`): a URL, not a file.
    pub remote: bool,
    /// A URL read with `--state-prefix`: the bytes of each frame member's data read for its
    /// state vectors ([`Zip::state_prefix`]); `None`, whole members.
    pub state_bytes: Option<u64>,
    pub members: Vec<Member>,
    pub index: Index,
    /// Set when the archive has no (readable) central directory: what the scan found.
    pub truncated: Option<Truncation>,
}

impl std::fmt::Debug for Zip {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Zip({}, {} members)",
            self.path.display(),
            self.members.len()
        )
    }
}

impl Zip {
    /// Open `path`: its central directory, or (none found) a scan of its local headers.
    pub fn open(path: &Path) -> Result<Zip> {
        let file = crate::fsx::open_input(path).map_err(|e| Error::new(path, e.to_string()))?;
        let len = file
            .metadata()
            .map_err(|e| Error::new(path, format!("cannot stat: {e}")))?
            .len();
        let file = Arc::new(file);
        let mut index = Index::default();
        let (members, truncated) = match central::read(&*file, len, &mut index) {
            Ok(Some(members)) => (members, None),
            Ok(None) => {
                index = Index::default();
                let (members, end) = scan::scan_file(&file, len, &mut index)
                    .map_err(|e| Error::new(path, format!("not a zip archive: {e}")))?;
                (members, Some(end))
            }
            Err(e) => return Err(Error::new(path, format!("not a readable zip archive: {e}"))),
        };
        index.finish();
        Ok(Zip {
            path: path.to_path_buf(),
            file,
            len,
            remote: false,
            state_bytes: None,
            members,
            index,
            truncated,
        })
    }

    /// An archive of `len` bytes behind `src` (a URL's ranges), named `path` in messages: its
    /// central directory only (a file still being uploaded has none: refused, not scanned).
    pub fn open_at(path: &Path, src: Arc<dyn ReadAt>, len: u64) -> Result<Zip> {
        let mut index = Index::default();
        let members = match central::read(&*src, len, &mut index) {
            Ok(Some(members)) => members,
            Ok(None) => {
                return Err(Error::new(
                    path,
                    "not a complete zip archive: no end-of-central-directory record in its last 64 KiB (a file still being uploaded, or not a zip)",
                ))
            }
            Err(e) => return Err(Error::new(path, format!("not a readable zip archive: {e}"))),
        };
        index.finish();
        Ok(Zip {
            path: path.to_path_buf(),
            file: src,
            len,
            remote: true,
            state_bytes: None,
            members,
            index,
            truncated: None,
        })
    }

    /// Members `ms` are about to be read (frames of a chunk, in order): a remote archive
    /// fetches them ahead, whole, or (`prefix`) their first `prefix` bytes of data.
    pub fn will_need(&self, ms: &[u32], prefix: Option<u64>, now: bool) {
        if !self.remote {
            return;
        }
        let ranges: Vec<(u64, u64)> = ms
            .iter()
            .filter_map(|&m| self.members.get(m as usize))
            .map(|m| {
                // The local header: its fixed part, the name, and an extra field as numpy and
                // Info-ZIP write it (a longer one costs one more small request).
                let head = LOCAL_FIXED + m.name_len as u64 + LOCAL_EXTRA_GUESS;
                let data = prefix.map_or(m.compressed, |p| p.min(m.compressed));
                (m.local, (m.local + head + data).min(self.len))
            })
            .collect();
        self.file.will_need(&ranges, now);
    }

    /// The state vectors of frame member `m` from the first bytes of its data alone
    /// (`--state-prefix`): the member inflated as a stream until the npz's four state members
    /// (CALVIN's writer puts them first) are read whole and CRC-checked. `None`: they are not
    /// all within `prefix` bytes (or the member is not laid out so): read the whole member.
    pub fn state_prefix(&self, m: u32, prefix: u64) -> ZResult<Option<Vec<Vec<u8>>>> {
        let mem = self.members[m as usize];
        check_limits(&mem, FRAME_LIMIT)?;
        self.will_need(&[m], Some(prefix), true);
        let at = self.data_at(&mem)?;
        let raw = self.raw(at, prefix.min(mem.compressed))?;
        let inner = match mem.method {
            0 => raw,
            _ => {
                // What the prefix inflates to (a DEFLATE stream cut short is fine here); the
                // state members of a CALVIN frame take ~1 KiB of it.
                let mut out = vec![0u8; mem.size.min(PREFIX_OUT) as usize];
                let mut d = flate2::Decompress::new(false);
                if d.decompress(&raw, &mut out, flate2::FlushDecompress::None)
                    .is_err()
                {
                    // Corrupt: the whole member's read says how.
                    return Ok(None);
                }
                out.truncate(d.total_out() as usize);
                out
            }
        };
        Ok(state_members(&inner))
    }

    /// The offset of member `m`'s data, from its local header (whose name and extra field
    /// lengths may differ from the central directory's).
    fn data_at(&self, m: &Member) -> ZResult<u64> {
        let fixed = LOCAL_FIXED as usize;
        let mut h = vec![0u8; fixed + m.name_len as usize];
        if m.local + h.len() as u64 > self.len {
            return Err(format!("local header at {} beyond the end", m.local));
        }
        self.file
            .read_exact_at(&mut h, m.local)
            .map_err(|e| format!("read failed: {e}"))?;
        if u32_at(&h, 0) != LOCAL_SIG {
            return Err(format!("no local header at byte {}", m.local));
        }
        let name = &h[fixed..];
        if u16_at(&h, 26) != m.name_len || crc32fast::hash(name) != m.name_crc {
            return Err(format!(
                "the local header at byte {} names {:?}, not this member (the central directory and the local header differ)",
                m.local,
                String::from_utf8_lossy(&name[..name.len().min(u16_at(&h, 26) as usize)])
            ));
        }
        let at = m.local + LOCAL_FIXED + u16_at(&h, 26) as u64 + u16_at(&h, 28) as u64;
        if at
            .checked_add(m.compressed)
            .is_none_or(|end| end > self.len)
        {
            return Err(format!(
                "member data at {at} (+{} bytes) runs past the end of the {}-byte archive",
                m.compressed, self.len
            ));
        }
        Ok(at)
    }

    pub(crate) fn raw(&self, at: u64, n: u64) -> ZResult<Vec<u8>> {
        let mut buf = vec![0u8; n as usize];
        self.file
            .read_exact_at(&mut buf, at)
            .map_err(|e| format!("read failed: {e}"))?;
        Ok(buf)
    }

    /// A member's bytes, whole and CRC-checked, refused above `limit` before allocating.
    pub fn read(&self, m: u32, limit: u64) -> ZResult<Vec<u8>> {
        let mi = m;
        let m = self.members[m as usize];
        check_limits(&m, limit)?;
        // Remote: header and data in one request.
        self.will_need(&[mi], None, true);
        let at = self.data_at(&m)?;
        let raw = self.raw(at, m.compressed)?;
        let bytes = match m.method {
            0 => raw,
            _ => archive::inflate(&raw, m.size)?,
        };
        if crc32fast::hash(&bytes) != m.crc {
            return Err("CRC-32 mismatch (corrupt data)".into());
        }
        Ok(bytes)
    }

    /// A member that is an npz: STORED, a window of the archive (its inner members are read
    /// one by one, with their own CRCs); DEFLATED, inflated once into memory.
    pub fn npz(&self, m: u32) -> ZResult<Archive> {
        let mem = self.members[m as usize];
        check_limits(&mem, FRAME_LIMIT)?;
        if mem.method == 0 {
            // Remote: the npz's own central directory (its last bytes) and the state members
            // (its first) are read; the rest as asked.
            if self.remote {
                let head = LOCAL_FIXED + mem.name_len as u64 + LOCAL_EXTRA_GUESS;
                let tail = mem.local + head + mem.compressed;
                self.file.will_need(
                    &[
                        (mem.local, mem.local + head + 4096),
                        (tail.saturating_sub(4096 + LOCAL_EXTRA_GUESS), tail),
                    ],
                    true,
                );
            }
            let base = self.data_at(&mem)?;
            return Archive::over(
                Bytes::File {
                    file: self.file.clone(),
                    base,
                },
                mem.size,
            );
        }
        Archive::over(Bytes::Mem(self.read(m, FRAME_LIMIT)?), mem.size)
    }

    /// Every member's data read back against its CRC-32, in parallel (`verify`); `done` hears
    /// the compressed bytes of each member checked. Problems as (member name, detail).
    pub fn check_members(&self, done: &(dyn Fn(u64) + Sync)) -> Vec<(String, String)> {
        use rayon::prelude::*;
        let names = self.names();
        (0..self.members.len())
            .into_par_iter()
            .filter_map(|i| {
                if crate::cancel::check().is_err() {
                    return Some((names[i].clone(), "stopped".to_string()));
                }
                let m = &self.members[i];
                let r = if m.size > SIDE_LIMIT || m.compressed > SIDE_LIMIT {
                    self.crc_streaming(m)
                } else {
                    self.read(i as u32, SIDE_LIMIT).map(|_| ())
                };
                done(m.compressed);
                r.err().map(|e| (names[i].clone(), e))
            })
            .collect()
    }

    /// CRC of a large member, read (and inflated) in 8 MiB pieces: bounded memory, whatever
    /// size its header claims.
    fn crc_streaming(&self, m: &Member) -> ZResult<()> {
        check_limits(m, u64::MAX)?;
        let at = self.data_at(m)?;
        let mut h = crc32fast::Hasher::new();
        let mut d = flate2::Decompress::new(false);
        let mut out = vec![0u8; 8 << 20];
        let mut produced = 0u64;
        let mut off = 0u64;
        while off < m.compressed {
            crate::cancel::check().map_err(|e| e.detail)?;
            let n = (m.compressed - off).min(8 << 20);
            let raw = self.raw(at + off, n)?;
            off += n;
            if m.method == 0 {
                h.update(&raw);
                produced += n;
                continue;
            }
            let mut input = &raw[..];
            while !input.is_empty() {
                let (i0, o0) = (d.total_in(), d.total_out());
                let st = d
                    .decompress(input, &mut out, flate2::FlushDecompress::None)
                    .map_err(|e| format!("invalid DEFLATE stream: {e}"))?;
                let (used, made) = ((d.total_in() - i0) as usize, (d.total_out() - o0) as usize);
                h.update(&out[..made]);
                produced += made as u64;
                input = &input[used..];
                if produced > m.size {
                    return Err(format!(
                        "inflates to more than the {} bytes claimed",
                        m.size
                    ));
                }
                if st == flate2::Status::StreamEnd || (used == 0 && made == 0) {
                    break;
                }
            }
        }
        if produced != m.size {
            return Err(format!("inflated {produced} of {} bytes", m.size));
        }
        (h.finalize() == m.crc)
            .then_some(())
            .ok_or_else(|| "CRC-32 mismatch (corrupt data)".to_string())
    }

    /// Member names in member order, rebuilt from the index (frames by their file name).
    pub fn names(&self) -> Vec<String> {
        names_of(&self.index, self.members.len())
    }
}

/// The names of `count` members recorded in `index` (before or after [`Index::finish`]).
pub(crate) fn names_of(index: &Index, count: usize) -> Vec<String> {
    let mut names = vec![String::new(); count];
    for (d, frames) in index.dirs.iter().zip(&index.frames) {
        for &(f, m) in frames {
            if let Some(n) = names.get_mut(m as usize) {
                *n = format!("{d}/episode_{f:07}.npz");
            }
        }
    }
    for (n, &m) in &index.files {
        if let Some(slot) = names.get_mut(m as usize) {
            *slot = n.clone();
        }
    }
    for (i, n) in names.iter_mut().enumerate() {
        if n.is_empty() {
            *n = format!("member {i}");
        }
    }
    names
}

pub(crate) fn check_limits(m: &Member, limit: u64) -> ZResult<()> {
    match m.method {
        0 if m.compressed != m.size => Err("stored member with two sizes".into()),
        0 | 8 if m.size > limit => Err(format!(
            "{} bytes, more than this file can be in CALVIN ({limit})",
            m.size
        )),
        // DEFLATE inflates at most ~1032:1: a larger claim is a lie, refused before allocating.
        8 if m.size / 1032 > m.compressed + 64 => Err(format!(
            "claims {} bytes from {} compressed, more than DEFLATE can hold",
            m.size, m.compressed
        )),
        0 | 8 => Ok(()),
        ENCRYPTED => Err("encrypted member".into()),
        x => Err(format!(
            "compression method {x} (CALVIN's archives use STORED or DEFLATED)"
        )),
    }
}

/// Is `path` a zip archive (by its first bytes: a local header, or an empty archive's end)?
pub fn is_zip(path: &Path) -> bool {
    let Ok(f) = crate::fsx::open_input(path) else {
        return false;
    };
    let mut b = [0u8; 4];
    f.read_exact_at(&mut b, 0).is_ok() && matches!(u32::from_le_bytes(b), LOCAL_SIG | EOCD_SIG)
}

/// The archive a DATASET names: a zip file, or a folder holding exactly one (beside, perhaps,
/// its `sha256sum.txt`). `None`: not an archive dataset.
pub fn archive_of(path: &Path) -> Result<Option<PathBuf>> {
    if path.is_file() {
        // An npz is a zip too (of npy members): one frame, not an archive of a dataset.
        let npz = path.extension().is_some_and(|e| e == "npz" || e == "npy");
        return Ok((!npz && is_zip(path)).then(|| path.to_path_buf()));
    }
    if !path.is_dir() {
        return Ok(None);
    }
    let mut zips: Vec<PathBuf> = std::fs::read_dir(path)
        .map_err(|e| Error::new(path, e.to_string()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "zip") && p.is_file())
        .collect();
    zips.sort();
    match zips.len() {
        0 => Ok(None),
        1 => Ok(zips.pop()),
        _ => Err(Error::new(
            path,
            format!(
                "holds {} zip archives ({}): name the one to read",
                zips.len(),
                zips.iter()
                    .map(|p| p
                        .file_name()
                        .unwrap_or_default()
                        .to_string_lossy()
                        .into_owned())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        )),
    }
}

/// Archives opened in this process, by path or URL: `report` opens its DATASET twice, and the
/// central directory of ABC takes seconds. A registry of what is open, not a setting: how an
/// archive is read comes with each call ([`ReadOptions`]).
static OPENED: std::sync::Mutex<Vec<(PathBuf, Arc<Zip>)>> = std::sync::Mutex::new(Vec::new());

/// The archive at `path`, opened once per process. It is handed up to `source::calvin` (which
/// reads the CALVIN layout in it): this module reads zips and knows nothing of that reader.
pub fn open_archive(path: &Path) -> Result<Arc<Zip>> {
    let mut opened = OPENED.lock().unwrap_or_else(|e| e.into_inner());
    Ok(match opened.iter().find(|(p, _)| p == path) {
        Some((_, z)) => z.clone(),
        None => {
            let z = Arc::new(Zip::open(path)?);
            opened.push((path.to_path_buf(), z.clone()));
            z
        }
    })
}

/// The zip archive at `url` (`http://` or `https://`), read by ranges as `opts` say.
pub fn open_url(url: &Path, opts: &ReadOptions) -> Result<Arc<Zip>> {
    let path = url.to_path_buf();
    let found = OPENED
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .iter()
        .find(|(p, _)| *p == path)
        .map(|(_, z)| z.clone());
    if let Some(z) = found {
        return Ok(z);
    }
    let s = url.to_str().ok_or_else(|| Error::new(url, "not a URL"))?;
    let remote = crate::source::http::open(s, opts)?;
    let len = remote.len;
    let mut z = Zip::open_at(url, remote, len)?;
    z.state_bytes = opts
        .state_prefix
        .then_some(crate::source::http::STATE_PREFIX);
    let z = Arc::new(z);
    // Every command opens the dataset, which reads every side file (the splits' .npy and
    // .yaml, each language folder's annotations): fetched together.
    let side: Vec<u32> = z.index.files.values().copied().collect();
    z.will_need(&side, None, true);
    OPENED
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .push((path, z.clone()));
    Ok(z)
}

/// Standard input, read once per process however often the dataset is opened (`report` opens
/// it twice): a registry of what was read, not a setting.
static STDIN: std::sync::Mutex<Option<Arc<stream::Streamed>>> = std::sync::Mutex::new(None);

/// DATASET `-`: the archive on standard input, read as `opts` say (`--sha256`, its memory
/// limit, where it spills, its progress bar).
pub fn open_stdin(opts: &ReadOptions) -> Result<Arc<stream::Streamed>> {
    let root = PathBuf::from("<stdin>");
    let s = {
        let mut cached = STDIN.lock().unwrap_or_else(|e| e.into_inner());
        match &*cached {
            Some(s) => s.clone(),
            None => {
                if std::io::IsTerminal::is_terminal(&std::io::stdin()) {
                    return Err(Error::new(
                        "-",
                        "DATASET - reads a zip archive from standard input, which is a terminal: pipe one in (curl -s URL | calvin-tool ... -)",
                    ));
                }
                let s = Arc::new(stream::read(std::io::stdin().lock(), &root, opts)?);
                if let Some(want) = &opts.sha256 {
                    if *want != s.sha256 {
                        return Err(Error::new(
                            "-",
                            format!(
                                "SHA-256 mismatch: the {} bytes read have {}, --sha256 expects {want}; nothing was written",
                                s.bytes, s.sha256
                            ),
                        ));
                    }
                }
                *cached = Some(s.clone());
                s
            }
        }
    };
    if s.members == 0 {
        return Err(Error::new(
            "-",
            format!(
                "no zip members in the {} bytes read from standard input",
                s.bytes
            ),
        ));
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A numpy-written npz of the fixtures: a real zip (zip64 extra fields, DEFLATE members).
    fn npz_bytes() -> Vec<u8> {
        std::fs::read(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("fixtures/mini_D/training/episode_0000070.npz"),
        )
        .unwrap()
    }

    fn write(dir: &Path, bytes: &[u8]) -> PathBuf {
        let p = dir.join("a.zip");
        std::fs::write(&p, bytes).unwrap();
        p
    }

    #[test]
    fn central_directory_and_scan_agree_on_a_numpy_zip() {
        let dir = crate::testing::tempdir().unwrap();
        let bytes = npz_bytes();
        let z = Zip::open(&write(dir.path(), &bytes)).unwrap();
        assert!(z.truncated.is_none());
        let names = z.names();
        assert_eq!(&names[..2], ["actions.npy", "rel_actions.npy"]);
        let actions = z.read(0, 1 << 20).unwrap();
        assert_eq!(&actions[..6], b"\x93NUMPY");
        // Without its last byte the end record is gone: the scan finds every member.
        let cut = Zip::open(&write(dir.path(), &bytes[..bytes.len() - 1])).unwrap();
        let t = cut.truncated.as_ref().unwrap();
        assert!(t.detail.contains("central directory"), "{}", t.detail);
        assert_eq!(cut.names(), names);
        assert_eq!(cut.read(0, 1 << 20).unwrap(), actions);
        // Cut inside member 3: members 0..3 complete, the end at member 3's header.
        let m3 = z.members[3].local;
        let part = Zip::open(&write(dir.path(), &bytes[..m3 as usize + 40])).unwrap();
        assert_eq!(part.members.len(), 3);
        assert_eq!(part.truncated.as_ref().unwrap().at, m3);
        assert_eq!(part.read(2, 1 << 20).unwrap(), z.read(2, 1 << 20).unwrap());
    }

    #[test]
    fn lying_sizes_are_refused_before_allocating() {
        let m = Member {
            local: 0,
            compressed: 100,
            size: 1 << 40,
            crc: 0,
            method: 8,
            name_len: 0,
            name_crc: 0,
        };
        let e = check_limits(&m, u64::MAX).unwrap_err();
        assert!(e.contains("more than DEFLATE can hold"), "{e}");
        let e = check_limits(&m, 1 << 20).unwrap_err();
        assert!(e.contains("more than this file can be"), "{e}");
        let stored = Member { method: 0, ..m };
        assert!(check_limits(&stored, u64::MAX)
            .unwrap_err()
            .contains("two sizes"));
    }

    #[test]
    fn index_keeps_the_last_copy_and_refuses_path_tricks() {
        let mut i = Index::default();
        for (n, name) in [
            "t/training/episode_0000005.npz",
            "t/training/ep_start_end_ids.npy",
            "t/training/episode_0000004.npz",
            "t/training/episode_0000005.npz",
            "t/training/lang_annotations/auto_lang_ann.npy",
            "../etc/passwd",
            "/abs.npy",
            "t/./x.npy",
            "t/training/",
        ]
        .iter()
        .enumerate()
        {
            i.add(name, n as u32);
        }
        i.finish();
        assert_eq!(i.refused_names, 3);
        assert_eq!(i.frames("t/training"), [(4, 2), (5, 3)]);
        assert_eq!(i.frame("t/training", 5), Some(3));
        assert_eq!(i.file("t/training/ep_start_end_ids.npy"), Some(1));
        let mut kids = i.children("t/training");
        kids.sort();
        assert_eq!(
            kids,
            [
                ("ep_start_end_ids.npy".to_string(), false),
                ("lang_annotations".to_string(), true)
            ]
        );
        assert!(i.is_dir("t") && i.is_dir("t/training/lang_annotations") && !i.is_dir("u"));
        assert_eq!(i.frame_dirs(), [("t/training", 2)]);
    }
}
