//! The central directory of a large archive: the end record (and its zip64 record and locator),
//! then the directory itself read through a 1 MiB buffer, never whole (ABC's is ~230 MB).

use std::io::{BufReader, Read};

use super::{u16_at, u32_at, Index, Member, ZResult, CENTRAL_SIG, ENCRYPTED, LOCAL_FIXED};
use crate::source::zipfmt::{self, EndRecord, Extent, ReadAt, CENTRAL_FIXED, EOCD_SEARCH};

/// `n` bytes from `at` of a [`ReadAt`], as a reader.
struct Window<'a> {
    src: &'a dyn ReadAt,
    at: u64,
    end: u64,
}

impl Read for Window<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = (buf.len() as u64).min(self.end - self.at) as usize;
        self.src.read_exact_at(&mut buf[..n], self.at)?;
        self.at += n as u64;
        Ok(n)
    }
}

fn read_at(file: &dyn ReadAt, len: u64, at: u64, n: u64) -> ZResult<Vec<u8>> {
    if at.checked_add(n).is_none_or(|e| e > len) {
        return Err(format!(
            "record at byte {at} (+{n}) beyond the end ({len} bytes)"
        ));
    }
    let mut b = vec![0u8; n as usize];
    file.read_exact_at(&mut b, at)
        .map_err(|e| format!("read failed: {e}"))?;
    Ok(b)
}

/// Where the central directory is; `None` without an end record.
pub fn locate(file: &dyn ReadAt, len: u64) -> ZResult<Option<EndRecord>> {
    // The last 16 KiB first (an archive without a long comment has its end record there):
    // over HTTP, the whole 64 KiB search would cost `info` several percent of a small archive.
    let near = len - (16u64 << 10).min(len);
    let mut start = near;
    let mut tail = read_at(file, len, start, len - start)?;
    let mut found = zipfmt::find_end(&tail, start);
    if found.is_none() && len - near < EOCD_SEARCH.min(len) {
        start = len - EOCD_SEARCH.min(len);
        tail = read_at(file, len, start, len - start)?;
        found = zipfmt::find_end(&tail, start);
    }
    let Some(e) = found else {
        return Ok(None);
    };
    EndRecord::parse(&tail, start, e, len, |at, n| read_at(file, len, at, n)).map(Some)
}

/// Members in central-directory order, their names into `index`; `None`: no end record.
pub fn read(file: &dyn ReadAt, len: u64, index: &mut Index) -> ZResult<Option<Vec<Member>>> {
    let Some(EndRecord {
        entries: count,
        cd_offset: offset,
        cd_size: size,
        ..
    }) = locate(file, len)?
    else {
        return Ok(None);
    };
    if offset.checked_add(size).is_none_or(|e| e > len) {
        return Err(format!(
            "central directory at byte {offset} (+{size}) beyond the end ({len} bytes)"
        ));
    }
    // A remote archive fetches the directory ahead, several ranges at once (ABC's is ~230 MB).
    file.will_need(&[(offset, offset + size)], true);
    let mut r = BufReader::with_capacity(
        1 << 20,
        Window {
            src: file,
            at: offset,
            end: offset + size,
        },
    );
    let mut members = Vec::with_capacity(count as usize);
    let mut fixed = [0u8; CENTRAL_FIXED as usize];
    let mut var = Vec::new();
    for i in 0..count {
        r.read_exact(&mut fixed)
            .map_err(|_| format!("central directory ends inside entry {i} of {count}"))?;
        if u32_at(&fixed, 0) != CENTRAL_SIG {
            return Err(format!("central directory entry {i} has no signature"));
        }
        let (n, x, c) = (
            u16_at(&fixed, 28) as usize,
            u16_at(&fixed, 30) as usize,
            u16_at(&fixed, 32) as usize,
        );
        var.resize(n + x + c, 0);
        r.read_exact(&mut var)
            .map_err(|_| format!("central directory ends inside entry {i} of {count}"))?;
        let mut m = Member {
            local: u32_at(&fixed, 42) as u64,
            compressed: u32_at(&fixed, 20) as u64,
            size: u32_at(&fixed, 24) as u64,
            crc: u32_at(&fixed, 16),
            method: u16_at(&fixed, 10),
            name_len: n as u16,
            name_crc: crc32fast::hash(&var[..n]),
        };
        let name = String::from_utf8_lossy(&var[..n]).into_owned();
        zipfmt::zip64_extra(
            &var[n..n + x],
            &mut m.size,
            &mut m.compressed,
            Some(&mut m.local),
        )
        .map_err(|e| format!("{name}: {e}"))?;
        if u16_at(&fixed, 8) & 1 != 0 {
            m.method = ENCRYPTED;
        }
        // Checked here, so that offsets later cannot overflow or leave the file.
        if m.local.checked_add(LOCAL_FIXED).is_none_or(|e| e > len) || m.compressed > len {
            return Err(format!("{name}: member outside the file"));
        }
        index.add(&name, members.len() as u32);
        members.push(m);
    }
    let extents: Vec<Extent> = members
        .iter()
        .map(|m| Extent {
            local: m.local,
            name_len: m.name_len as u64,
            compressed: m.compressed,
        })
        .collect();
    let names = super::names_of(index, members.len());
    zipfmt::check_extents(&extents, offset, |i| names[i].clone())?;
    Ok(Some(members))
}
