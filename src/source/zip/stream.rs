//! DATASET `-`: a zip archive read once from standard input (`curl -s URL | calvin-tool convert -`),
//! never stored. Members may come in any order (`zip -r` stores directory order, side files may
//! come last), so the reader keeps what state-only outputs need and builds the dataset at the end.
//!
//! Memory is bounded by `--stream-memory-mb` (M) whatever the stream holds (docs/reliability.md):
//!
//! - each frame's four state vectors (432 bytes a frame) and the side files a CALVIN split uses
//!   (`ep_start_end_ids.npy`, `ep_lens.npy`, `scene_info.npy`, `statistics.yaml` in a folder,
//!   `auto_lang_ann.npy` and `embeddings.npy` in a `lang_*` folder; at most [`MAX_SIDE_FILES`]
//!   of them, [`SIDE_TOTAL`] bytes together) are held in memory up to M/2, beyond it in
//!   unlinked files beside OUT (gone with the process, whatever ends it);
//! - the index (16 bytes a frame and its folder's name; decode errors kept once per distinct
//!   text, at most [`MAX_ERRORS`] of them) is refused past max(M/2, [`INDEX_FLOOR`]);
//! - every other member is read past and only counted: its name is not kept;
//! - in flight: one member (up to the 64 MiB frame limit) and a batch being parsed (at most
//!   [`BATCH`] frames and [`BATCH_BYTES`]).
//!
//! Images and depth are dropped as they pass: outputs that need them say so. Frames are
//! inflated and parsed on every core, in batches, while the pipe is read. The SHA-256 of every
//! byte read is kept, for `--sha256`.

use std::fs::File;
use std::io::{Read, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use sha2::{Digest, Sha256};

use super::scan::{Pipe, Scanner, Want};
use super::{Index, Truncation};
use crate::error::{Error, Result};
use crate::model::Frame;
use crate::source::calvin::archive::{self, Archive, Bytes};
use crate::source::calvin::npz::{self, Npz};
use crate::source::zipfmt::{self, EOCD_SEARCH, FRAME_LIMIT};
use crate::source::ReadOptions;

const RECORD: usize = 8 + 8 * (15 + 24 + 7 + 7);
/// A state row held in memory.
const FRAME_MEM: u64 = std::mem::size_of::<Frame>() as u64;

/// Side files kept from one stream, and their bytes together: a CALVIN archive has two
/// splits' six side files and a few `lang_*` folders (tens of MB); more is not one dataset.
pub const MAX_SIDE_FILES: usize = 64;
pub const SIDE_TOTAL: u64 = 2 << 30;
/// One side file read from a stream, held whole while it arrives: the largest CALVIN has is
/// tens of MB (`auto_lang_ann.npy` with embeddings); a larger one needs the seekable `.zip`.
pub const STREAM_SIDE_LIMIT: u64 = 256 << 20;
/// Distinct frame-decode error texts kept (each up to [`ERROR_TEXT`] bytes); beyond, one text
/// stands for the rest.
pub const MAX_ERRORS: usize = 1024;
const ERROR_TEXT: usize = 400;
/// The index may always take this much (~250,000 frames), however small `--stream-memory-mb` is.
pub const INDEX_FLOOR: u64 = 4 << 20;
/// A parse batch is flushed at this many raw bytes (or [`BATCH`] frames).
pub const BATCH_BYTES: usize = 32 << 20;

/// Bytes held in memory by rows and side files, against half of `--stream-memory-mb`, and
/// where the rest spills.
struct Budget {
    limit: u64,
    used: u64,
    /// [`ReadOptions::spill_dir`].
    spill_dir: Option<PathBuf>,
}

impl Budget {
    fn take(&mut self, n: u64) -> bool {
        if self.used + n <= self.limit {
            self.used += n;
            true
        } else {
            false
        }
    }
}

/// An unlinked file in the spill folder, made on first use.
fn spill_file(dir: Option<&Path>, what: &str) -> Result<File> {
    let dir = dir.ok_or_else(|| {
            Error::msg(format!(
                "the stream's {what} exceed half the --stream-memory-mb limit, and this command has no OUT to spill beside: raise the limit"
            ))
        })?;
    unlinked_file(dir)
}

/// State rows: the first ones in memory, the rest in an unlinked file.
struct Records {
    mem: Vec<Frame>,
    spill: Option<File>,
    spilled: u64,
}

impl Records {
    fn push(&mut self, f: Frame, budget: &mut Budget) -> Result<u32> {
        let slot = self.mem.len() as u64 + self.spilled;
        let slot = u32::try_from(slot).map_err(|_| Error::msg("more than 2^32 frames"))?;
        if self.spilled == 0 && budget.take(FRAME_MEM) {
            self.mem.push(f);
            return Ok(slot);
        }
        if self.spill.is_none() {
            self.spill = Some(spill_file(budget.spill_dir.as_deref(), "state rows")?);
        }
        let mut b = [0u8; RECORD];
        b[..8].copy_from_slice(&f.frame.to_le_bytes());
        let vals = f
            .robot_obs
            .iter()
            .chain(&f.scene_obs)
            .chain(&f.actions)
            .chain(&f.rel_actions);
        for (i, v) in vals.enumerate() {
            b[8 + 8 * i..16 + 8 * i].copy_from_slice(&v.to_le_bytes());
        }
        let file = self.spill.as_mut().expect("spill file");
        file.write_all(&b)
            .map_err(|e| Error::msg(format!("spilling state rows: {e}")))?;
        self.spilled += 1;
        Ok(slot)
    }

    fn get(&self, slot: u32) -> std::result::Result<Frame, String> {
        let slot = slot as usize;
        if slot < self.mem.len() {
            return Ok(self.mem[slot].clone());
        }
        let file = self.spill.as_ref().ok_or("no such row")?;
        let mut b = [0u8; RECORD];
        file.read_exact_at(&mut b, ((slot - self.mem.len()) * RECORD) as u64)
            .map_err(|e| format!("reading spilled state rows: {e}"))?;
        let v = |i: usize| f64::from_le_bytes(b[8 + 8 * i..16 + 8 * i].try_into().expect("8"));
        let mut f = Frame {
            frame: u64::from_le_bytes(b[..8].try_into().expect("8")),
            robot_obs: [0.0; 15],
            scene_obs: [0.0; 24],
            actions: [0.0; 7],
            rel_actions: [0.0; 7],
        };
        for (k, x) in f
            .robot_obs
            .iter_mut()
            .chain(&mut f.scene_obs)
            .chain(&mut f.actions)
            .chain(&mut f.rel_actions)
            .enumerate()
        {
            *x = v(k);
        }
        Ok(f)
    }
}

/// A file with no name in `dir` (O_TMPFILE): nothing to clean up after a kill.
fn unlinked_file(dir: &Path) -> Result<File> {
    use std::os::unix::fs::OpenOptionsExt;
    std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .custom_flags(libc::O_TMPFILE | libc::O_CLOEXEC)
        .mode(0o600)
        .open(dir)
        .map_err(|e| {
            Error::new(
                dir,
                format!("cannot create an unnamed spill file here ({e}): raise --stream-memory-mb to keep every state row in memory"),
            )
        })
}

/// Is `name` a side file a CALVIN split uses, where a split has it?
fn is_side_file(name: &str) -> bool {
    let mut parts = name.rsplit('/');
    let file = parts.next().unwrap_or("");
    let parent = parts.next().unwrap_or("");
    match file {
        "ep_start_end_ids.npy" | "ep_lens.npy" | "scene_info.npy" | "statistics.yaml" => true,
        "auto_lang_ann.npy" | "embeddings.npy" => parent.starts_with("lang_"),
        _ => false,
    }
}

/// The side files kept: in memory within the budget, else in an unlinked file.
#[derive(Default)]
struct Sides {
    names: Vec<String>,
    held: Vec<Held>,
    spill: Option<File>,
    spilled: u64,
    total: u64,
}

enum Held {
    Mem(Vec<u8>),
    Spilled {
        at: u64,
        len: u64,
    },
    /// Replaced by a later member of the same name (its memory given back).
    Gone,
}

impl Sides {
    /// Keep `bytes` as side file `name`; its id. A later copy of a name replaces the earlier.
    fn keep(&mut self, name: &str, bytes: Vec<u8>, budget: &mut Budget) -> Result<u32> {
        let len = bytes.len() as u64;
        if let Some(i) = self.names.iter().position(|n| n == name) {
            if let Held::Mem(b) = &self.held[i] {
                budget.used -= b.len() as u64;
            }
            self.held[i] = Held::Gone;
        } else if self.names.len() >= MAX_SIDE_FILES {
            return Err(Error::msg(format!(
                "the stream holds more than {MAX_SIDE_FILES} CALVIN side files (the last: {name}): not one CALVIN dataset"
            )));
        }
        self.total += len;
        if self.total > SIDE_TOTAL {
            return Err(Error::msg(format!(
                "the stream's side files hold more than {SIDE_TOTAL} bytes together (at {name}): not one CALVIN dataset"
            )));
        }
        let held = if budget.take(len) {
            Held::Mem(bytes)
        } else {
            if self.spill.is_none() {
                self.spill = Some(spill_file(budget.spill_dir.as_deref(), "side files")?);
            }
            let f = self.spill.as_mut().expect("spill file");
            f.write_all(&bytes)
                .map_err(|e| Error::msg(format!("spilling side files: {e}")))?;
            let at = self.spilled;
            self.spilled += len;
            Held::Spilled { at, len }
        };
        self.names.push(name.to_string());
        self.held.push(held);
        Ok(self.held.len() as u32 - 1)
    }

    fn get(&self, i: u32) -> std::result::Result<Vec<u8>, String> {
        match &self.held[i as usize] {
            Held::Mem(b) => Ok(b.clone()),
            Held::Spilled { at, len } => {
                let mut b = vec![0u8; *len as usize];
                let f = self.spill.as_ref().ok_or("no spill file")?;
                f.read_exact_at(&mut b, *at)
                    .map_err(|e| format!("reading a spilled side file: {e}"))?;
                Ok(b)
            }
            Held::Gone => Err("replaced by a later member of the same name".into()),
        }
    }
}

/// Decode errors, each distinct text once.
#[derive(Default)]
struct Errors {
    texts: Vec<String>,
    ids: std::collections::HashMap<String, u32>,
}

impl Errors {
    fn id(&mut self, mut e: String) -> u32 {
        if e.len() > ERROR_TEXT {
            let mut cut = ERROR_TEXT;
            while !e.is_char_boundary(cut) {
                cut -= 1;
            }
            e.truncate(cut);
            e.push_str("...");
        }
        if let Some(&i) = self.ids.get(&e) {
            return i;
        }
        if self.texts.len() >= MAX_ERRORS {
            e = format!(
                "does not decode (more than {MAX_ERRORS} different errors in this stream: this one's text was not kept)"
            );
            if let Some(&i) = self.ids.get(&e) {
                return i;
            }
        }
        let i = self.texts.len() as u32;
        self.ids.insert(e.clone(), i);
        self.texts.push(e);
        i
    }

    fn bytes(&self) -> u64 {
        self.texts.iter().map(|t| 2 * t.len() as u64 + 64).sum()
    }
}

/// What the index keeps of a member (8 bytes).
#[derive(Debug, Clone, Copy)]
enum Entry {
    Frame(u32),
    Side(u32),
    Bad(u32),
}

/// What arrived through the pipe.
pub struct Streamed {
    /// The name paths start with (`<stdin>`).
    pub root: PathBuf,
    pub index: Index,
    entries: Vec<Entry>,
    records: Records,
    sides: Sides,
    errors: Errors,
    /// Members in the stream, kept or not.
    pub members: u64,
    pub truncated: Option<Truncation>,
    /// Bytes read from the pipe, and their SHA-256 (hex).
    pub bytes: u64,
    pub sha256: String,
}

impl std::fmt::Debug for Streamed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Streamed({} bytes, {} members)",
            self.bytes, self.members
        )
    }
}

impl Streamed {
    pub fn file(&self, m: u32) -> std::result::Result<Vec<u8>, String> {
        match self.entries[m as usize] {
            Entry::Side(i) => self.sides.get(i),
            Entry::Bad(e) => Err(self.errors.texts[e as usize].clone()),
            Entry::Frame(_) => Err("not kept from the stream".into()),
        }
    }

    pub fn frame(&self, m: u32, frame: u64) -> std::result::Result<Frame, String> {
        match self.entries[m as usize] {
            Entry::Frame(slot) => {
                let f = self.records.get(slot)?;
                debug_assert_eq!(f.frame, frame);
                Ok(f)
            }
            Entry::Bad(e) => Err(self.errors.texts[e as usize].clone()),
            Entry::Side(_) => Err("not kept from the stream".into()),
        }
    }

    /// Frames held, and how many of them were spilled to disk.
    pub fn held(&self) -> (u64, u64) {
        (
            self.records.mem.len() as u64 + self.records.spilled,
            self.records.spilled,
        )
    }
}

/// Counts and hashes every byte read.
struct Hashing<R: Read> {
    r: R,
    h: Sha256,
    n: u64,
    bar: indicatif::ProgressBar,
}

impl<R: Read> Read for Hashing<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.r.read(buf)?;
        self.h.update(&buf[..n]);
        self.n += n as u64;
        self.bar.set_position(self.n);
        Ok(n)
    }
}

/// A member's bytes as the scanner gave them, and whether they are inflated already.
struct Raw {
    member: u32,
    frame: u64,
    bytes: Vec<u8>,
    inflated: bool,
    method: u16,
    size: u64,
    crc: u32,
}

/// Inflate (if the scanner did not), check, and parse a frame member's state vectors.
fn parse_frame(r: Raw) -> std::result::Result<Frame, String> {
    let bytes = if r.inflated {
        r.bytes
    } else {
        let b = match r.method {
            0 if r.bytes.len() as u64 == r.size => r.bytes,
            0 => return Err("stored member with two sizes".into()),
            8 => archive::inflate(&r.bytes, r.size)?,
            x => return Err(format!("compression method {x}")),
        };
        if crc32fast::hash(&b) != r.crc {
            return Err("CRC-32 mismatch (corrupt data)".into());
        }
        b
    };
    let len = bytes.len() as u64;
    let a = Archive::over(Bytes::Mem(bytes), len)?;
    let mut z = Npz::with(Path::new(""), a);
    z.frame(r.frame).map_err(|e| e.detail)
}

/// What the read keeps of the frames: an entry a kept member, the state rows, the error texts,
/// and the memory they take.
struct Kept {
    entries: Vec<Entry>,
    records: Records,
    errors: Errors,
    budget: Budget,
}

impl Kept {
    /// Parse a batch of frame members on every core and fill in their entries.
    fn flush(&mut self, batch: &mut Vec<Raw>) -> Result<()> {
        let parsed: Vec<(u32, std::result::Result<Frame, String>)> = std::mem::take(batch)
            .into_par_iter()
            .map(|r| (r.member, parse_frame(r)))
            .collect();
        for (m, f) in parsed {
            self.entries[m as usize] = match f {
                Ok(f) => Entry::Frame(self.records.push(f, &mut self.budget)?),
                Err(e) => Entry::Bad(self.errors.id(e)),
            };
        }
        crate::cancel::check()
    }
}

/// Members parsed in parallel per batch: bounds the raw bytes held (~64 x 0.3 MB).
pub const BATCH: usize = 64;

/// Read an archive from `input` to its end. `root` names it in messages; `opts` gives the
/// memory limit, the spill folder and whether the bar shows.
pub fn read(input: impl Read, root: &Path, opts: &ReadOptions) -> Result<Streamed> {
    let bar = crate::progress::bytes_bar("reading the archive from the pipe", opts.quiet);
    let hashing = Hashing {
        r: input,
        h: Sha256::new(),
        n: 0,
        bar: bar.clone(),
    };
    let mut s = Scanner::new(Pipe(std::io::BufReader::with_capacity(1 << 20, hashing)));
    let memory = opts.stream_memory;
    let budget = Budget {
        limit: memory / 2,
        used: 0,
        spill_dir: opts.spill_dir.clone(),
    };
    let index_limit = (memory / 2).max(INDEX_FLOOR);
    let mut held = Kept {
        entries: Vec::new(),
        records: Records {
            mem: Vec::new(),
            spill: None,
            spilled: 0,
        },
        errors: Errors::default(),
        budget,
    };
    let mut sides = Sides::default();
    let mut index = Index::default();
    let mut members = 0u64;
    let mut batch: Vec<Raw> = Vec::new();
    let mut batch_bytes = 0usize;
    let end = loop {
        let mut h = match s.next_header().map_err(|e| Error::new(root, e))? {
            Ok(h) => h,
            Err(end) => break end,
        };
        members += 1;
        let file = h.name.rsplit('/').next().unwrap_or("");
        let frame = npz::frame_id(file).filter(|&f| f <= u32::MAX as u64);
        let side = frame.is_none() && is_side_file(&h.name);
        let want = match (frame, side) {
            (Some(_), _) => Want::Raw(FRAME_LIMIT),
            (None, true) => Want::Data(STREAM_SIDE_LIMIT),
            _ => Want::Skip,
        };
        let Some(data) = s.data(&mut h, want).map_err(|e| Error::new(root, e))? else {
            break super::scan::End::Cut {
                at: h.member.local,
                detail: format!(
                    "the archive ends at byte {}, inside {} (from byte {})",
                    s.pos, h.name, h.member.local
                ),
            };
        };
        if frame.is_none() && !side {
            // Read past and counted: nothing of it is kept, its name included.
            continue;
        }
        let m = held.entries.len() as u32;
        index.add(&h.name, m);
        // Everything the index keeps counts against the limit: a stream of empty members with
        // long names, or of tiny broken frames, must not grow memory with the bytes piped.
        let index_bytes = index.bytes() + 8 * held.entries.len() as u64 + held.errors.bytes();
        if index_bytes > index_limit {
            return Err(Error::new(
                root,
                format!(
                    "the stream's index of {} frames and side files holds {index_bytes} bytes, past its share of --stream-memory-mb ({index_limit} bytes): raise the limit",
                    held.entries.len()
                ),
            ));
        }
        match (data, frame) {
            (Err(e), _) => {
                let e = held.errors.id(e);
                held.entries.push(Entry::Bad(e));
            }
            (Ok(b), None) => {
                let id = sides
                    .keep(&h.name, b, &mut held.budget)
                    .map_err(|e| Error::new(root, e.detail))?;
                held.entries.push(Entry::Side(id));
            }
            (Ok(bytes), Some(frame)) => {
                // Filled in when the batch is parsed.
                held.entries.push(Entry::Bad(u32::MAX));
                batch_bytes += bytes.len();
                batch.push(Raw {
                    member: m,
                    frame,
                    bytes,
                    inflated: h.inflated,
                    method: h.member.method,
                    size: h.member.size,
                    crc: h.member.crc,
                });
                if batch.len() >= BATCH || batch_bytes >= BATCH_BYTES {
                    held.flush(&mut batch)?;
                    batch_bytes = 0;
                }
            }
        }
    };
    held.flush(&mut batch)?;
    // The central directory (and anything after the members): read to the end for the digest;
    // the end record must be there for the archive to be complete.
    let mut tail: Vec<u8> = Vec::new();
    let mut tail_at = s.pos;
    let mut buf = vec![0u8; 1 << 16];
    let keep = EOCD_SEARCH as usize;
    loop {
        let n = match s.r.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(Error::new(root, format!("reading the pipe: {e}"))),
        };
        s.pos += n as u64;
        tail.extend_from_slice(&buf[..n]);
        if tail.len() > 4 * keep {
            let cut = tail.len() - keep;
            tail.drain(..cut);
            tail_at += cut as u64;
        }
    }
    if tail.len() > keep {
        let cut = tail.len() - keep;
        tail.drain(..cut);
        tail_at += cut as u64;
    }
    let total = s.pos;
    let complete_end = zipfmt::find_end(&tail, tail_at).is_some();
    let truncated = match end {
        super::scan::End::Central(_) if complete_end => None,
        super::scan::End::Central(at) => Some(Truncation {
            at,
            len: total,
            detail: format!(
                "the central directory (from byte {at}) is cut off at byte {total}: all {members} members before it are complete"
            ),
        }),
        super::scan::End::Cut { at, detail } => Some(Truncation {
            at,
            len: total,
            detail,
        }),
    };
    bar.finish_and_clear();
    index.finish();
    let Pipe(r) = s.r;
    let hashing = r.into_inner();
    Ok(Streamed {
        root: root.to_path_buf(),
        index,
        entries: held.entries,
        records: held.records,
        sides,
        errors: held.errors,
        members,
        truncated,
        bytes: hashing.n,
        sha256: hex(&hashing.h.finalize()),
    })
}

pub fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}
