//! Local-header scan: an archive without its central directory (a truncated or still-downloading
//! file), or one arriving through a pipe. Members are walked from byte 0: sizes from the local
//! header or its zip64 extra (Python's `zipfile` with `force_zip64`), or, for a member followed
//! by a data descriptor (Info-ZIP and Python writing to a pipe), from inflating its DEFLATE
//! stream to its end. The walk stops at the central directory (every member seen), at the end
//! of the bytes (a truncated archive: [`Truncation`] says where), or at bytes that are no
//! header. Memory: one member's data at most, bounded by the caller's limit.

use std::fs::File;
use std::io::{BufRead, BufReader, Read, Seek};

use flate2::{Decompress, FlushDecompress, Status};

use super::{
    u16_at, u32_at, u64_at, Index, Member, Truncation, ZResult, CENTRAL_SIG, DESCRIPTOR_SIG,
    ENCRYPTED, EOCD_SIG, LOCAL_FIXED, LOCAL_SIG, ZIP64_EOCD_SIG,
};
use crate::source::zipfmt;

/// Bytes the scan reads from: a file (data skipped by seeking) or a pipe (read and dropped).
pub trait Input: BufRead {
    fn skip(&mut self, n: u64) -> std::io::Result<()>;
}

impl Input for BufReader<File> {
    fn skip(&mut self, n: u64) -> std::io::Result<()> {
        let n = i64::try_from(n).map_err(std::io::Error::other)?;
        self.seek_relative(n)
    }
}

/// A pipe (standard input, a `curl` stream): skipping reads.
pub struct Pipe<R: Read>(pub BufReader<R>);

impl<R: Read> Read for Pipe<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        self.0.read(buf)
    }
}
impl<R: Read> BufRead for Pipe<R> {
    fn fill_buf(&mut self) -> std::io::Result<&[u8]> {
        self.0.fill_buf()
    }
    fn consume(&mut self, n: usize) {
        self.0.consume(n)
    }
}
impl<R: Read> Input for Pipe<R> {
    fn skip(&mut self, n: u64) -> std::io::Result<()> {
        let got = std::io::copy(&mut (&mut self.0).take(n), &mut std::io::sink())?;
        if got < n {
            return Err(std::io::ErrorKind::UnexpectedEof.into());
        }
        Ok(())
    }
}

/// One local header as read.
#[derive(Debug, Clone)]
pub struct Local {
    pub name: String,
    pub member: Member,
    /// Sizes and CRC come after the data (a data descriptor).
    pub descriptor: bool,
    zip64: bool,
    /// The data handed back is inflated and CRC-checked (always, except [`Want::Raw`] of a
    /// member whose sizes the header gave).
    pub inflated: bool,
}

/// What the scan met instead of a next member.
#[derive(Debug)]
pub enum End {
    /// The central directory begins here: every member was seen.
    Central(u64),
    /// The bytes end (or stop being a zip) at `at`, after the last complete member.
    Cut { at: u64, detail: String },
}

pub struct Scanner<R: Input> {
    pub r: R,
    pub pos: u64,
    /// Members whose data was read completely.
    pub complete: u64,
}

/// What to do with a member's data.
pub enum Want {
    Skip,
    /// Read it whole (inflated, CRC-checked) up to this many bytes.
    Data(u64),
    /// As `Data`, but a member of known size comes back as stored (compressed, unchecked):
    /// the caller inflates it on another core.
    Raw(u64),
}

/// A member's data, or why it could not be had (the scan goes on after it).
pub type Data = std::result::Result<Vec<u8>, String>;

impl<R: Input> Scanner<R> {
    pub fn new(r: R) -> Self {
        Scanner {
            r,
            pos: 0,
            complete: 0,
        }
    }

    /// Fill `buf` or report how much there was (0 at a clean end).
    fn read_full(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let mut got = 0;
        while got < buf.len() {
            match self.r.read(&mut buf[got..]) {
                Ok(0) => break,
                Ok(n) => got += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
        self.pos += got as u64;
        Ok(got)
    }

    /// The next local header, or where the members end.
    pub fn next_header(&mut self) -> ZResult<std::result::Result<Local, End>> {
        crate::cancel::check().map_err(|e| e.detail)?;
        let at = self.pos;
        let cut = |detail: String| Ok(Err(End::Cut { at, detail }));
        let mut fixed = [0u8; LOCAL_FIXED as usize];
        let got = self.read_full(&mut fixed[..4]).map_err(|e| e.to_string())?;
        if got == 0 {
            return cut(format!(
                "the archive ends at byte {at} with no central directory"
            ));
        }
        if got < 4 {
            return cut(format!("the archive ends inside a header at byte {at}"));
        }
        match u32_at(&fixed, 0) {
            LOCAL_SIG => {}
            CENTRAL_SIG | EOCD_SIG | ZIP64_EOCD_SIG => return Ok(Err(End::Central(at))),
            sig => {
                return cut(format!(
                    "no zip header at byte {at} (found {sig:#010x}): not a zip from here on"
                ))
            }
        }
        let got = self.read_full(&mut fixed[4..]).map_err(|e| e.to_string())?;
        if got < fixed.len() - 4 {
            return cut(format!("the archive ends inside a header at byte {at}"));
        }
        let (n, x) = (u16_at(&fixed, 26) as usize, u16_at(&fixed, 28) as usize);
        let mut var = vec![0u8; n + x];
        if self.read_full(&mut var).map_err(|e| e.to_string())? < var.len() {
            return cut(format!("the archive ends inside a header at byte {at}"));
        }
        let flags = u16_at(&fixed, 6);
        let mut member = Member {
            local: at,
            compressed: u32_at(&fixed, 18) as u64,
            size: u32_at(&fixed, 22) as u64,
            crc: u32_at(&fixed, 14),
            method: u16_at(&fixed, 8),
            name_len: n as u16,
            name_crc: crc32fast::hash(&var[..n]),
        };
        let name = String::from_utf8_lossy(&var[..n]).into_owned();
        let zip64 = zipfmt::has_zip64(&var[n..]);
        zipfmt::zip64_extra(&var[n..], &mut member.size, &mut member.compressed, None)
            .map_err(|e| format!("{name} (byte {at}): {e}"))?;
        if flags & 1 != 0 {
            member.method = ENCRYPTED;
        }
        Ok(Ok(Local {
            name,
            member,
            descriptor: flags & 8 != 0,
            zip64,
            inflated: false,
        }))
    }

    /// Read or skip the data of `h` (and its descriptor). `Ok(None)`: the bytes ended inside
    /// it (the caller stops: a truncated archive). The member's sizes are final afterwards.
    pub fn data(&mut self, h: &mut Local, want: Want) -> ZResult<Option<Data>> {
        let m = &mut h.member;
        let sized = !h.descriptor || m.compressed != 0 || m.size != 0;
        let out: Data;
        let raw = matches!(want, Want::Raw(_));
        let want = match want {
            Want::Raw(l) => Want::Data(l),
            w => w,
        };
        h.inflated = !raw;
        if h.descriptor && m.method == 8 {
            // Sizes unknown until the descriptor: inflate to the stream's end.
            h.inflated = true;
            let limit = match want {
                Want::Data(l) | Want::Raw(l) => l,
                Want::Skip => 0,
            };
            match self.inflate_stream(limit)? {
                None => return Ok(None),
                Some((data, compressed, size)) => {
                    m.compressed = compressed;
                    m.size = size;
                    out = data;
                }
            }
        } else if h.descriptor && !sized {
            if m.method == 0 && h.name.ends_with('/') {
                out = Ok(Vec::new());
            } else {
                return Err(format!(
                    "{} (byte {}): a STORED member with a data descriptor: its end cannot be found without the central directory",
                    h.name, m.local
                ));
            }
        } else {
            match want {
                Want::Data(limit) | Want::Raw(limit)
                    if m.size <= limit && m.compressed <= limit.max(1 << 20) =>
                {
                    if let Err(e) = super::check_limits(m, limit) {
                        if self.r.skip(m.compressed).is_err() {
                            return Ok(None);
                        }
                        self.pos += m.compressed;
                        self.complete += 1;
                        return Ok(Some(Err(e)));
                    }
                    let mut raw = vec![0u8; m.compressed as usize];
                    if self.read_full(&mut raw).map_err(|e| e.to_string())? < raw.len() {
                        return Ok(None);
                    }
                    out = match m.method {
                        _ if !h.inflated => Ok(raw),
                        0 if m.compressed == m.size => Ok(raw),
                        0 => Err("stored member with two sizes".into()),
                        8 => crate::source::calvin::archive::inflate(&raw, m.size),
                        ENCRYPTED => Err("encrypted member".into()),
                        x => Err(format!("compression method {x}")),
                    };
                }
                Want::Data(limit) | Want::Raw(limit) => {
                    out = Err(format!(
                        "{} bytes, more than this file can be in CALVIN ({limit})",
                        m.size
                    ));
                    if self.r.skip(m.compressed).is_err() {
                        return Ok(None);
                    }
                    self.pos += m.compressed;
                }
                Want::Skip => {
                    if self.r.skip(m.compressed).is_err() {
                        return Ok(None);
                    }
                    self.pos += m.compressed;
                    out = Ok(Vec::new());
                }
            }
        }
        if h.descriptor {
            let mut d = [0u8; 24];
            let want_len = if h.zip64 { 20 } else { 12 };
            if self.read_full(&mut d[..4]).map_err(|e| e.to_string())? < 4 {
                return Ok(None);
            }
            let off = if u32_at(&d, 0) == DESCRIPTOR_SIG {
                4
            } else {
                0
            };
            let rest = want_len + off - 4;
            if self
                .read_full(&mut d[4..4 + rest])
                .map_err(|e| e.to_string())?
                < rest
            {
                return Ok(None);
            }
            m.crc = u32_at(&d, off);
            let (c, s) = if h.zip64 {
                (u64_at(&d, off + 4), u64_at(&d, off + 12))
            } else {
                (u32_at(&d, off + 4) as u64, u32_at(&d, off + 8) as u64)
            };
            if c != m.compressed || s != m.size {
                return Err(format!(
                    "{} (byte {}): its data descriptor says {c} bytes ({s} inflated), the data has {} ({})",
                    h.name, m.local, m.compressed, m.size
                ));
            }
        }
        self.complete += 1;
        // The CRC: only of data actually read (a skipped member is checked by `verify`).
        let out = out.and_then(|b| match want {
            Want::Data(_) if h.inflated && crc32fast::hash(&b) != m.crc => {
                Err("CRC-32 mismatch (corrupt data)".to_string())
            }
            _ => Ok(b),
        });
        Ok(Some(out))
    }

    /// Inflate a DEFLATE stream of unknown length from the input: (data or why not, compressed
    /// bytes, inflated bytes). Output beyond `limit` is counted, not kept. `None`: input ended.
    #[allow(clippy::type_complexity)]
    fn inflate_stream(&mut self, limit: u64) -> ZResult<Option<(Data, u64, u64)>> {
        let mut d = Decompress::new(false);
        let mut out: Vec<u8> = Vec::new();
        let mut scratch = vec![0u8; 64 << 10];
        let mut over = false;
        loop {
            let buf = self.r.fill_buf().map_err(|e| e.to_string())?;
            if buf.is_empty() {
                return Ok(None);
            }
            let (in0, out0) = (d.total_in(), d.total_out());
            let status = d
                .decompress(buf, &mut scratch, FlushDecompress::None)
                .map_err(|e| format!("invalid DEFLATE stream at byte {}: {e}", self.pos))?;
            let used = (d.total_in() - in0) as usize;
            let made = (d.total_out() - out0) as usize;
            self.r.consume(used);
            self.pos += used as u64;
            if !over {
                if out.len() as u64 + made as u64 > limit {
                    over = true;
                    out = Vec::new();
                } else {
                    out.extend_from_slice(&scratch[..made]);
                }
            }
            if status == Status::StreamEnd {
                let data = if over {
                    Err(format!(
                        "{} bytes, more than this file can be in CALVIN ({limit})",
                        d.total_out()
                    ))
                } else {
                    Ok(out)
                };
                return Ok(Some((data, d.total_in(), d.total_out())));
            }
            if used == 0 && made == 0 {
                return Err(format!("DEFLATE stream stalled at byte {}", self.pos));
            }
        }
    }
}

/// Scan a file without a central directory: its members (complete ones only) into `index`.
pub fn scan_file(file: &File, len: u64, index: &mut Index) -> ZResult<(Vec<Member>, Truncation)> {
    let f = file.try_clone().map_err(|e| e.to_string())?;
    // Small buffer: a header is ~100 bytes and the data between headers is skipped by seeking.
    let mut s = Scanner::new(BufReader::with_capacity(4096, f));
    s.r.rewind().map_err(|e| e.to_string())?;
    let mut members = Vec::new();
    let end = loop {
        let mut h = match s.next_header()? {
            Ok(h) => h,
            Err(end) => break end,
        };
        let at = h.member.local;
        // Skipping past the end "succeeds" on a file: check against its length first.
        // (A zip64 extra may claim any size: checked arithmetic.)
        if !h.descriptor
            && s.pos
                .checked_add(h.member.compressed)
                .is_none_or(|end| end > len)
        {
            break End::Cut {
                at,
                detail: format!(
                    "the archive ends at byte {len}, inside {} (its {} bytes start at byte {})",
                    h.name, h.member.compressed, s.pos
                ),
            };
        }
        match s.data(&mut h, Want::Skip) {
            Ok(Some(_)) if s.pos <= len => {}
            Ok(_) => {
                break End::Cut {
                    at,
                    detail: format!("the archive ends at byte {len}, inside {}", h.name),
                }
            }
            Err(e) => break End::Cut { at, detail: e },
        }
        index.add(&h.name, members.len() as u32);
        members.push(h.member);
    };
    let truncation = match end {
        End::Central(at) => Truncation {
            at,
            len,
            detail: format!(
                "the central directory (from byte {at}) is cut off at byte {len}: all {} members before it are complete",
                members.len()
            ),
        },
        End::Cut { at, detail } => Truncation { at, len, detail },
    };
    Ok((members, truncation))
}
