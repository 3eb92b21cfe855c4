//! DATASET `-`: a zip archive read once from standard input (`curl -s URL | calvin-tool convert -`),
//! never stored. Members may come in any order (`zip -r` stores directory order, side files may
//! come last), so the reader keeps what state-only outputs need and builds the dataset at the end:
//!
//! - each frame's four state vectors (432 bytes a frame: frame id, RO, stored SO, actions,
//!   relative actions), in memory up to `--stream-memory-mb` (default 512 MiB, ~1.2 M frames),
//!   beyond it in an unlinked file beside OUT (gone with the process, whatever ends it);
//! - the side files (`*.npy`, `*.yaml`: tens of MB), whole;
//! - the index: 8 bytes a frame and an entry a member.
//!
//! Images and depth are dropped as they pass: outputs that need them say so. Frames are
//! inflated and parsed on every core, in batches, while the pipe is read. The SHA-256 of every
//! byte read is kept, for `--sha256`.

use std::fs::File;
use std::io::{Read, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use rayon::prelude::*;
use sha2::{Digest, Sha256};

use super::scan::{Pipe, Scanner, Want};
use super::{Index, Truncation, FRAME_LIMIT, SIDE_LIMIT};
use crate::error::{Error, Result};
use crate::model::Frame;
use crate::source::calvin::archive::{self, Archive, Bytes};
use crate::source::calvin::npz::{self, Npz};

/// Where a run that reads a pipe may spill state rows: set by commands that write OUT (the
/// folder that holds OUT's staging), before the dataset is opened.
static SPILL_DIR: Mutex<Option<PathBuf>> = Mutex::new(None);
/// `--stream-memory-mb`, in bytes.
static MEMORY: Mutex<u64> = Mutex::new(512 << 20);

pub fn set_memory_limit(bytes: u64) {
    *MEMORY.lock().unwrap_or_else(|e| e.into_inner()) = bytes;
}

/// Spill beside `out` (where its staging folder goes): its nearest existing ancestor.
pub fn spill_beside(out: &Path) {
    let abs = std::path::absolute(out).unwrap_or(out.to_path_buf());
    let mut dir = abs.parent().map(Path::to_path_buf);
    while let Some(d) = &dir {
        if d.is_dir() {
            break;
        }
        dir = d.parent().map(Path::to_path_buf);
    }
    *SPILL_DIR.lock().unwrap_or_else(|e| e.into_inner()) = dir;
}

const RECORD: usize = 8 + 8 * (15 + 24 + 7 + 7);

/// State rows: the first ones in memory, the rest in an unlinked file.
struct Records {
    mem: Vec<Frame>,
    cap: usize,
    spill: Option<File>,
    spilled: u64,
}

impl Records {
    fn push(&mut self, f: Frame) -> Result<u32> {
        let slot = self.mem.len() as u64 + self.spilled;
        let slot = u32::try_from(slot).map_err(|_| Error::msg("more than 2^32 frames"))?;
        if self.mem.len() < self.cap {
            self.mem.push(f);
            return Ok(slot);
        }
        if self.spill.is_none() {
            let dir = SPILL_DIR
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .clone()
                .ok_or_else(|| {
                    Error::msg(format!(
                        "the stream holds more than {} frames, the --stream-memory-mb limit, and this command has no OUT to spill beside: raise the limit",
                        self.cap
                    ))
                })?;
            self.spill = Some(unlinked_file(&dir)?);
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

#[derive(Debug)]
enum Entry {
    Skipped,
    Side(Vec<u8>),
    Frame(u32),
    Bad(String),
}

/// What arrived through the pipe.
pub struct Streamed {
    /// The name paths start with (`<stdin>`).
    pub root: PathBuf,
    pub index: Index,
    entries: Vec<Entry>,
    records: Records,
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
            self.bytes,
            self.entries.len()
        )
    }
}

impl Streamed {
    pub fn file(&self, m: u32) -> std::result::Result<Vec<u8>, String> {
        match &self.entries[m as usize] {
            Entry::Side(b) => Ok(b.clone()),
            Entry::Bad(e) => Err(e.clone()),
            _ => Err("not kept from the stream".into()),
        }
    }

    pub fn frame(&self, m: u32, frame: u64) -> std::result::Result<Frame, String> {
        match &self.entries[m as usize] {
            Entry::Frame(slot) => {
                let f = self.records.get(*slot)?;
                debug_assert_eq!(f.frame, frame);
                Ok(f)
            }
            Entry::Bad(e) => Err(e.clone()),
            _ => Err("not kept from the stream".into()),
        }
    }

    /// Frames that did not decode, by member: (member, why).
    pub fn bad_frames(&self) -> impl Iterator<Item = (u32, &str)> {
        self.entries
            .iter()
            .enumerate()
            .filter_map(|(i, e)| match e {
                Entry::Bad(why) => Some((i as u32, why.as_str())),
                _ => None,
            })
    }

    pub fn entries_len(&self) -> usize {
        self.entries.len()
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

/// Members parsed in parallel per batch: bounds the raw bytes held (~64 x 0.3 MB).
const BATCH: usize = 64;

/// Read an archive from `input` to its end. `root` names it in messages.
pub fn read(input: impl Read, root: &Path, quiet: bool) -> Result<Streamed> {
    let bar = crate::progress::bytes_bar("reading the archive from the pipe", quiet);
    let hashing = Hashing {
        r: input,
        h: Sha256::new(),
        n: 0,
        bar: bar.clone(),
    };
    let mut s = Scanner::new(Pipe(std::io::BufReader::with_capacity(1 << 20, hashing)));
    let cap = (*MEMORY.lock().unwrap_or_else(|e| e.into_inner()) / RECORD as u64) as usize;
    let mut records = Records {
        mem: Vec::new(),
        cap,
        spill: None,
        spilled: 0,
    };
    let mut index = Index::default();
    let mut entries: Vec<Entry> = Vec::new();
    let mut batch: Vec<Raw> = Vec::new();
    let flush = |batch: &mut Vec<Raw>, entries: &mut Vec<Entry>, records: &mut Records| {
        let parsed: Vec<(u32, std::result::Result<Frame, String>)> = std::mem::take(batch)
            .into_par_iter()
            .map(|r| (r.member, parse_frame(r)))
            .collect();
        for (m, f) in parsed {
            entries[m as usize] = match f {
                Ok(f) => Entry::Frame(records.push(f)?),
                Err(e) => Entry::Bad(e),
            };
        }
        crate::cancel::check()
    };
    let end = loop {
        let mut h = match s.next_header().map_err(|e| Error::new(root, e))? {
            Ok(h) => h,
            Err(end) => break end,
        };
        let file = h.name.rsplit('/').next().unwrap_or("");
        let frame = npz::frame_id(file);
        let side = frame.is_none() && (file.ends_with(".npy") || file.ends_with(".yaml"));
        let want = match (frame, side) {
            (Some(_), _) => Want::Raw(FRAME_LIMIT),
            (None, true) => Want::Data(SIDE_LIMIT),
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
        let m = entries.len() as u32;
        index.add(&h.name, m);
        let data = match (data, frame, side) {
            (Err(e), _, _) => {
                entries.push(Entry::Bad(e));
                continue;
            }
            (Ok(b), None, true) => {
                entries.push(Entry::Side(b));
                continue;
            }
            (Ok(b), _, _) => {
                entries.push(Entry::Skipped);
                b
            }
        };
        if let Some(frame) = frame {
            let bytes = data;
            batch.push(Raw {
                member: m,
                frame,
                bytes,
                inflated: h.inflated,
                method: h.member.method,
                size: h.member.size,
                crc: h.member.crc,
            });
            if batch.len() >= BATCH {
                flush(&mut batch, &mut entries, &mut records)?;
            }
        }
    };
    flush(&mut batch, &mut entries, &mut records)?;
    // The central directory (and anything after the members): read to the end for the digest;
    // the end record must be last for the archive to be complete.
    let mut tail: Vec<u8> = Vec::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = match s.r.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(Error::new(root, format!("reading the pipe: {e}"))),
        };
        s.pos += n as u64;
        tail.extend_from_slice(&buf[..n]);
        let keep = 0x1_0000 + 22;
        if tail.len() > 4 * keep {
            tail.drain(..tail.len() - keep);
        }
    }
    let total = s.pos;
    let complete_end = tail.len() >= 22
        && (0..=tail.len() - 22).rev().any(|i| {
            super::u32_at(&tail, i) == super::EOCD_SIG
                && i + 22 + super::u16_at(&tail, i + 20) as usize == tail.len()
        });
    let truncated = match end {
        super::scan::End::Central(at) if complete_end => {
            let _ = at;
            None
        }
        super::scan::End::Central(at) => Some(Truncation {
            at,
            len: total,
            detail: format!(
                "the central directory (from byte {at}) is cut off at byte {total}: all {} members before it are complete",
                entries.len()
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
        entries,
        records,
        truncated,
        bytes: hashing.n,
        sha256: hex(&hashing.h.finalize()),
    })
}

pub fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}
