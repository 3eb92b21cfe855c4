//! The central directory of a large archive: the end record (and its zip64 record and locator),
//! then the directory itself read through a 1 MiB buffer, never whole (ABC's is ~230 MB).

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::os::unix::fs::FileExt;

use super::{
    u16_at, u32_at, u64_at, Index, Member, ZResult, CENTRAL_SIG, ENCRYPTED, EOCD_SIG, LOCAL_FIXED,
    ZIP64_EOCD_SIG, ZIP64_LOCATOR_SIG,
};

/// The smallest central-directory record: what bounds a claimed member count.
const CENTRAL_FIXED: u64 = 46;

fn read_at(file: &File, len: u64, at: u64, n: u64) -> ZResult<Vec<u8>> {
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

/// Where the central directory is: (entries, offset, size); `None` without an end record.
pub fn locate(file: &File, len: u64) -> ZResult<Option<(u64, u64, u64)>> {
    if len < 22 {
        return Ok(None);
    }
    let start = len - (22 + 0xFFFF).min(len);
    let tail = read_at(file, len, start, len - start)?;
    let Some(e) = (0..=tail.len() - 22).rev().find(|&i| {
        u32_at(&tail, i) == EOCD_SIG && i + 22 + u16_at(&tail, i + 20) as usize == tail.len()
    }) else {
        return Ok(None);
    };
    let mut count = u16_at(&tail, e + 10) as u64;
    let mut size = u32_at(&tail, e + 12) as u64;
    let mut offset = u32_at(&tail, e + 16) as u64;
    let eocd_at = start + e as u64;
    if count == 0xFFFF || size == 0xFFFF_FFFF || offset == 0xFFFF_FFFF {
        // The zip64 locator sits right before the end record.
        if eocd_at < 20 {
            return Err("zip64 sizes without a zip64 locator".into());
        }
        let loc = read_at(file, len, eocd_at - 20, 20)?;
        if u32_at(&loc, 0) != ZIP64_LOCATOR_SIG {
            return Err("zip64 sizes without a zip64 locator".into());
        }
        let rec = read_at(file, len, u64_at(&loc, 8), 56)?;
        if u32_at(&rec, 0) != ZIP64_EOCD_SIG {
            return Err("bad zip64 end-of-central-directory record".into());
        }
        count = u64_at(&rec, 32);
        size = u64_at(&rec, 40);
        offset = u64_at(&rec, 48);
    }
    if offset.checked_add(size).is_none_or(|x| x > len) {
        return Err(format!(
            "central directory at byte {offset} (+{size}) outside the {len}-byte file"
        ));
    }
    if count > size / CENTRAL_FIXED {
        return Err(format!(
            "{count} members claimed in a {size}-byte central directory"
        ));
    }
    Ok(Some((count, offset, size)))
}

/// Members in central-directory order, their names into `index`; `None`: no end record.
pub fn read(file: &File, len: u64, index: &mut Index) -> ZResult<Option<Vec<Member>>> {
    let Some((count, offset, size)) = locate(file, len)? else {
        return Ok(None);
    };
    let mut f = file.try_clone().map_err(|e| format!("cannot read: {e}"))?;
    f.seek(SeekFrom::Start(offset))
        .map_err(|e| format!("seek failed: {e}"))?;
    let mut r = BufReader::with_capacity(1 << 20, f.take(size));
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
        };
        let name = String::from_utf8_lossy(&var[..n]).into_owned();
        zip64_extra(&var[n..n + x], &mut m, true).map_err(|e| format!("{name}: {e}"))?;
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
    Ok(Some(members))
}

/// Zip64 extended information (id 1): the 64-bit values of the fields stored as 0xFFFFFFFF, in
/// the order size, compressed, local offset. `central`: the record may hold the offset.
pub fn zip64_extra(mut x: &[u8], m: &mut Member, central: bool) -> ZResult<()> {
    while x.len() >= 4 {
        let (id, n) = (u16_at(x, 0), u16_at(x, 2) as usize);
        if 4 + n > x.len() {
            return Err("corrupt extra field".into());
        }
        if id == 1 {
            let mut f = &x[4..4 + n];
            let fields: Vec<&mut u64> = if central {
                vec![&mut m.size, &mut m.compressed, &mut m.local]
            } else {
                vec![&mut m.size, &mut m.compressed]
            };
            for v in fields {
                if *v == 0xFFFF_FFFF {
                    if f.len() < 8 {
                        return Err("short zip64 field".into());
                    }
                    *v = u64_at(f, 0);
                    f = &f[8..];
                }
            }
        }
        x = &x[4 + n..];
    }
    Ok(())
}
