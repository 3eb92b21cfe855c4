//! Where a CALVIN layout's files are: a folder on disk, a zip archive read in place, or an
//! archive that arrived through a pipe. The CALVIN reader asks this for every file it reads, so
//! one reader serves all three. Paths keep the archive's path as their first part
//! (`task_D_D.zip/task_D_D/training/episode_0000000.npz`): errors name the member that way.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::npz::{self, Npz};
use crate::error::{Error, IoContext, Result};
use crate::model::Frame;
use crate::source::zip::{stream::Streamed, Truncation, Zip};
use crate::source::zipfmt::{FRAME_LIMIT, SIDE_LIMIT};

/// A folder's frame ids (sorted) and its other entries as (name, is_folder).
pub type Listing = (Vec<u64>, Vec<(String, bool)>);

#[derive(Debug, Clone, Default)]
pub enum Tree {
    #[default]
    Disk,
    Zip(Arc<Zip>),
    Stream(Arc<Streamed>),
}

impl Tree {
    /// The archive's own path (every path of the tree starts with it).
    pub fn root(&self) -> &Path {
        match self {
            Tree::Disk => Path::new(""),
            Tree::Zip(z) => &z.path,
            Tree::Stream(s) => &s.root,
        }
    }

    fn index(&self) -> Option<&crate::source::zip::Index> {
        match self {
            Tree::Disk => None,
            Tree::Zip(z) => Some(&z.index),
            Tree::Stream(s) => Some(&s.index),
        }
    }

    /// A path of the tree as a member name (`a/b/c`, no leading slash).
    fn name(&self, p: &Path) -> Option<String> {
        let rel = p.strip_prefix(self.root()).ok()?;
        let parts: Vec<&str> = rel.iter().map(|c| c.to_str()).collect::<Option<_>>()?;
        Some(parts.join("/"))
    }

    pub fn is_archive(&self) -> bool {
        !matches!(self, Tree::Disk)
    }

    /// A truncated archive's end (none for a folder or a complete archive).
    pub fn truncation(&self) -> Option<&Truncation> {
        match self {
            Tree::Disk => None,
            Tree::Zip(z) => z.truncated.as_ref(),
            Tree::Stream(s) => s.truncated.as_ref(),
        }
    }

    pub fn is_file(&self, p: &Path) -> bool {
        match (self.index(), self.name(p)) {
            (None, _) => p.is_file(),
            (Some(i), Some(n)) => i.file(&n).is_some(),
            (Some(_), None) => false,
        }
    }

    pub fn is_dir(&self, p: &Path) -> bool {
        match (self.index(), self.name(p)) {
            (None, _) => p.is_dir(),
            (Some(i), Some(n)) => i.is_dir(&n),
            (Some(_), None) => false,
        }
    }

    /// A FIFO, socket or device where a file is expected (a folder only): its kind.
    pub fn special_file(&self, p: &Path) -> Option<&'static str> {
        match self {
            Tree::Disk => crate::fsx::special_kind(p),
            _ => None,
        }
    }

    /// A whole file (a side file), refused above `limit` bytes before it is read.
    pub fn read(&self, p: &Path, limit: u64) -> Result<Vec<u8>> {
        let member = |i: &crate::source::zip::Index| {
            self.name(p)
                .and_then(|n| i.file(&n))
                .ok_or_else(|| Error::new(p, "missing"))
        };
        match self {
            Tree::Disk => {
                if let Ok(m) = std::fs::metadata(p) {
                    if m.len() > limit {
                        return Err(Error::new(
                            p,
                            format!("{} bytes: more than a CALVIN side file ({limit})", m.len()),
                        ));
                    }
                }
                crate::fsx::read_input(p).at(p)
            }
            Tree::Zip(z) => z
                .read(member(&z.index)?, limit.min(SIDE_LIMIT))
                .map_err(|e| Error::new(p, e)),
            Tree::Stream(s) => {
                let b = s.file(member(&s.index)?).map_err(|e| Error::new(p, e))?;
                if b.len() as u64 > limit {
                    return Err(Error::new(
                        p,
                        format!(
                            "{} bytes, more than this file can be in CALVIN ({limit})",
                            b.len()
                        ),
                    ));
                }
                Ok(b)
            }
        }
    }

    /// What `dir` holds: the frame ids of its `episode_*.npz` (sorted), and its other files and
    /// folders as (name, is_folder). On disk one listing of the folder (500k entries in CALVIN)
    /// gives both.
    pub fn listing(&self, dir: &Path) -> Result<Listing> {
        let (mut ids, other) = match self.index() {
            None => {
                let (mut ids, mut other) = (Vec::new(), Vec::new());
                for entry in std::fs::read_dir(dir).at(dir)? {
                    let entry = entry.at(dir)?;
                    let Some(name) = entry.file_name().to_str().map(str::to_string) else {
                        continue;
                    };
                    match npz::frame_id(&name) {
                        Some(id) => ids.push(id),
                        None => {
                            let d = entry.file_type().is_ok_and(|t| t.is_dir());
                            other.push((name, d));
                        }
                    }
                }
                (ids, other)
            }
            Some(i) => match self.name(dir) {
                None => (Vec::new(), Vec::new()),
                Some(n) => (
                    i.frames(&n).iter().map(|&(f, _)| f as u64).collect(),
                    i.children(&n),
                ),
            },
        };
        ids.sort_unstable();
        ids.dedup();
        Ok((ids, other))
    }

    /// Frame ids of the `episode_*.npz` in `dir`, sorted.
    pub fn frame_ids(&self, dir: &Path) -> Result<Vec<u64>> {
        Ok(self.listing(dir)?.0)
    }

    fn member(&self, dir: &Path, frame: u64) -> Result<u32> {
        let i = self.index().expect("an archive");
        self.name(dir)
            .and_then(|n| i.frame(&n, frame))
            .ok_or_else(|| Error::new(npz::frame_file(dir, frame), "missing frame file"))
    }

    /// One frame file opened for its members (images, depth, headers).
    pub fn npz(&self, dir: &Path, frame: u64) -> Result<Npz> {
        let path = npz::frame_file(dir, frame);
        match self {
            Tree::Disk => Npz::open(&path),
            Tree::Zip(z) => {
                crate::cancel::check()?;
                let m = self.member(dir, frame)?;
                let a = z.npz(m).map_err(|e| Error::new(&path, e))?;
                Ok(Npz::with(&path, a))
            }
            Tree::Stream(_) => Err(Error::new(
                &path,
                "an archive read from a pipe keeps only the state vectors: images, depth and npz members need a seekable archive (give the .zip file)",
            )),
        }
    }

    /// A frame file's bytes whole, as they are (from an archive: its member inflated and
    /// CRC-checked; the npz inside is not opened). `--to calvin` copies frames this way.
    pub fn frame_bytes(&self, dir: &Path, frame: u64) -> Result<Vec<u8>> {
        let path = npz::frame_file(dir, frame);
        match self {
            Tree::Disk => crate::fsx::read_input(&path).at(&path),
            Tree::Zip(z) => {
                crate::cancel::check()?;
                let m = self.member(dir, frame)?;
                z.read(m, FRAME_LIMIT)
                    .map_err(|e| Error::new(&path, e))
            }
            Tree::Stream(_) => Err(Error::new(
                &path,
                "an archive read from a pipe keeps only the state vectors: whole frames need a seekable archive (give the .zip file)",
            )),
        }
    }

    /// A frame's whole member checked against the archive's CRC-32. A STORED member is read as
    /// a window (only the inner members a command needs, each with its own CRC-32), so a flipped
    /// byte elsewhere in it is not seen by a conversion, whose output it cannot change; `validate`
    /// calls this to find it, as `zipfile` and `verify` would. A DEFLATED member is checked
    /// whenever it is inflated; a folder's npz has no outer CRC.
    pub fn check_member_crc(&self, dir: &Path, frame: u64) -> Result<()> {
        match self {
            Tree::Zip(z) => {
                let m = self.member(dir, frame)?;
                if z.members[m as usize].method == 0 {
                    z.read(m, FRAME_LIMIT)
                        .map_err(|e| Error::new(npz::frame_file(dir, frame), e))?;
                }
                Ok(())
            }
            _ => Ok(()),
        }
    }

    /// Frames `first..=last` of `dir` are about to be read for their state vectors: a remote
    /// archive fetches them ahead (their first bytes with `--state-prefix`). `now`: before
    /// anything announced earlier.
    pub fn will_need(&self, dir: &Path, first: u64, last: u64, now: bool) {
        let prefix = match self {
            Tree::Zip(z) => z.state_bytes,
            _ => None,
        };
        self.announce(dir, first, last, now, prefix);
    }

    /// Frames `first..=last` of `dir` are about to be read whole (`--to calvin` copies their
    /// members): a remote archive fetches them ahead, whole whatever `--state-prefix` says.
    pub fn will_need_whole(&self, dir: &Path, first: u64, last: u64, now: bool) {
        self.announce(dir, first, last, now, None);
    }

    fn announce(&self, dir: &Path, first: u64, last: u64, now: bool, prefix: Option<u64>) {
        let Tree::Zip(z) = self else { return };
        if !z.remote {
            return;
        }
        let Some(n) = self.name(dir) else { return };
        let frames = z.index.frames(&n);
        let lo = frames.partition_point(|&(f, _)| (f as u64) < first);
        let hi = frames.partition_point(|&(f, _)| (f as u64) <= last);
        let ms: Vec<u32> = frames[lo..hi].iter().map(|&(_, m)| m).collect();
        z.will_need(&ms, prefix, now);
    }

    /// A frame's state vectors as a hint, for what is written before the frame itself (an MCAP
    /// file's TCP path goes out with its first frame). From a DEFLATED member of a local archive
    /// (CALVIN's release zips) they come from the member's first bytes (`Zip::state_prefix`:
    /// inflated until the four state members are read, CRC-checked), not from inflating the
    /// whole member a second time: that doubled the outer inflate of a full convert. A later
    /// duplicate of a state member (numpy reads the last) is not seen here, so the caller checks
    /// the hint against the exact frame when it reads that. Elsewhere: `read_frame`.
    pub fn state_hint(&self, dir: &Path, frame: u64) -> Result<Frame> {
        if let Tree::Zip(z) = self {
            let m = self.member(dir, frame)?;
            if !z.remote && z.members[m as usize].method != 0 {
                let path = npz::frame_file(dir, frame);
                if let Some(bufs) = z
                    .state_prefix(m, crate::source::http::STATE_PREFIX)
                    .map_err(|e| Error::new(&path, e))?
                {
                    return npz::state_frame(&path, frame, &bufs);
                }
            }
        }
        self.read_frame(dir, frame)
    }

    /// The state vectors of one frame.
    pub fn read_frame(&self, dir: &Path, frame: u64) -> Result<Frame> {
        match self {
            Tree::Zip(z) if z.state_bytes.is_some() => {
                let m = self.member(dir, frame)?;
                let path = npz::frame_file(dir, frame);
                match z
                    .state_prefix(m, z.state_bytes.unwrap_or_default())
                    .map_err(|e| Error::new(&path, e))?
                {
                    Some(bufs) => npz::state_frame(&path, frame, &bufs),
                    None => self.npz(dir, frame)?.frame(frame),
                }
            }
            Tree::Stream(s) => {
                let m = self.member(dir, frame)?;
                s.frame(m, frame)
                    .map_err(|e| Error::new(npz::frame_file(dir, frame), e))
            }
            _ => self.npz(dir, frame)?.frame(frame),
        }
    }
}

/// The dataset root inside an archive: the folder holding `training/` and/or `validation/` (or
/// a split folder's own contents), whatever the top folder is called. Found from the folders
/// that hold frames or `ep_start_end_ids.npy`, so a truncated archive without side files works.
pub fn archive_root(tree: &Tree) -> Result<PathBuf> {
    let i = tree.index().expect("an archive");
    let root = tree.root().to_path_buf();
    let mut split_dirs: Vec<String> = i
        .frame_dirs()
        .into_iter()
        .map(|(d, _)| d.to_string())
        .chain(
            i.file_names()
                .filter_map(|n| n.strip_suffix("ep_start_end_ids.npy"))
                .map(|d| d.trim_end_matches('/').to_string()),
        )
        .collect();
    split_dirs.sort();
    split_dirs.dedup();
    let parent = |d: &str| {
        d.rsplit_once('/')
            .map_or(String::new(), |(p, _)| p.to_string())
    };
    let leaf = |d: &str| {
        d.rsplit_once('/')
            .map_or(d.to_string(), |(_, l)| l.to_string())
    };
    let named: Vec<&String> = split_dirs
        .iter()
        .filter(|d| matches!(leaf(d).as_str(), "training" | "validation"))
        .collect();
    let at = |rel: &str| {
        if rel.is_empty() {
            root.clone()
        } else {
            root.join(rel)
        }
    };
    if let Some(first) = named.first() {
        let p = parent(first);
        if let Some(other) = named.iter().find(|d| parent(d) != p) {
            return Err(Error::new(
                &root,
                format!(
                    "holds CALVIN splits under two roots ({first} and {other}): one dataset per archive"
                ),
            ));
        }
        return Ok(at(&p));
    }
    match split_dirs.as_slice() {
        [one] => Ok(at(one)),
        [] => Err(Error::new(
            &root,
            "no CALVIN split in this archive: no episode_*.npz and no ep_start_end_ids.npy",
        )),
        more => Err(Error::new(
            &root,
            format!(
                "holds frames in {} folders, none called training or validation ({}): not one CALVIN dataset",
                more.len(),
                more.join(", ")
            ),
        )),
    }
}
