//! Zip's on-disk records, parsed in one place for both zip readers: the outer archive
//! (`source/zip`: CALVIN's release zips) and the npz container of every frame
//! (`source/calvin/archive.rs`). A fix here (a fuzz finding, a refusal) reaches both.
//!
//! - signatures and little-endian fields;
//! - the end-of-central-directory search ([`find_end`]): the record at the very end, or, as
//!   Python's `zipfile` reads it, one followed by appended bytes when its central directory
//!   ends right before it;
//! - the end record and its zip64 record ([`EndRecord::parse`]), single-disk archives only;
//! - the zip64 extended-information extra field ([`zip64_extra`]);
//! - member ranges ([`check_extents`]): members that overlap one another or the central
//!   directory ("better zip bombs": many entries inflating one member) are refused.
//!
//! Leaf module: it uses nothing of the crate.

/// A frame npz (~0.3-0.6 MB in CALVIN) claiming more than this is refused before allocating.
/// Kept with the format, not in `source::zip`: the zip reader and the CALVIN reader (its
/// `side_limit`, its tree's reads) bound their reads by it and by [`SIDE_LIMIT`] alike.
pub const FRAME_LIMIT: u64 = 64 << 20;
/// A side file (`auto_lang_ann.npy` with embeddings is tens of MB); each is bounded further by
/// what it can hold for the frames present (`source::calvin::side_limit`).
pub const SIDE_LIMIT: u64 = 1 << 30;

pub const LOCAL_SIG: u32 = 0x0403_4b50;
pub const CENTRAL_SIG: u32 = 0x0201_4b50;
pub const EOCD_SIG: u32 = 0x0605_4b50;
pub const ZIP64_EOCD_SIG: u32 = 0x0606_4b50;
pub const ZIP64_LOCATOR_SIG: u32 = 0x0706_4b50;
pub const DESCRIPTOR_SIG: u32 = 0x0807_4b50;
/// Fixed part of a local header.
pub const LOCAL_FIXED: u64 = 30;
/// Fixed part of a central-directory entry: what bounds a claimed member count.
pub const CENTRAL_FIXED: u64 = 46;
/// Fixed part of the end record (a comment of up to 64 KiB may follow).
pub const EOCD_FIXED: usize = 22;
/// How far from the end an end record may start: the fixed part and the longest comment.
pub const EOCD_SEARCH: u64 = EOCD_FIXED as u64 + 0xFFFF;
const ZIP64_LOCATOR_LEN: u64 = 20;
const ZIP64_EOCD_LEN: u64 = 56;

/// A zip problem, phrased for the user (the caller names the file).
pub type ZResult<T> = std::result::Result<T, String>;

/// Bytes at an offset, from several threads at once: a file (`pread`), or an archive behind a
/// URL (`source::http`, HTTP range requests through a local cache). Both zip readers read
/// through this, so an archive on a server is read exactly as one on disk.
pub trait ReadAt: Send + Sync {
    fn read_exact_at(&self, buf: &mut [u8], at: u64) -> std::io::Result<()>;
    /// Byte ranges `[start, end)` about to be read, in the order they will be: a remote
    /// source fetches them ahead, several at a time (`now`: before what was announced earlier,
    /// a reader is about to wait for them). A file ignores it (the kernel reads ahead).
    fn will_need(&self, _ranges: &[(u64, u64)], _now: bool) {}
}

impl ReadAt for std::fs::File {
    fn read_exact_at(&self, buf: &mut [u8], at: u64) -> std::io::Result<()> {
        std::os::unix::fs::FileExt::read_exact_at(self, buf, at)
    }
}

pub fn u16_at(b: &[u8], i: usize) -> u16 {
    u16::from_le_bytes([b[i], b[i + 1]])
}
pub fn u32_at(b: &[u8], i: usize) -> u32 {
    u32::from_le_bytes(b[i..i + 4].try_into().expect("4 bytes"))
}
pub fn u64_at(b: &[u8], i: usize) -> u64 {
    u64::from_le_bytes(b[i..i + 8].try_into().expect("8 bytes"))
}

/// The end record's position in `tail` (the last bytes of the file, at most [`EOCD_SEARCH`]
/// of them, starting at byte `tail_at` of it): the record whose comment ends the file, else
/// the last record followed by appended bytes whose central directory ends right where it
/// starts (Python's `zipfile` reads such files; a stray signature inside data is no record).
pub fn find_end(tail: &[u8], tail_at: u64) -> Option<usize> {
    if tail.len() < EOCD_FIXED {
        return None;
    }
    let sig_at = |i: usize| u32_at(tail, i) == EOCD_SIG;
    let comment = |i: usize| u16_at(tail, i + 20) as usize;
    let last = tail.len() - EOCD_FIXED;
    if let Some(i) = (0..=last)
        .rev()
        .find(|&i| sig_at(i) && i + EOCD_FIXED + comment(i) == tail.len())
    {
        return Some(i);
    }
    (0..=last).rev().find(|&i| {
        if !sig_at(i) || i + EOCD_FIXED + comment(i) > tail.len() {
            return false;
        }
        let (size, offset) = (u32_at(tail, i + 12) as u64, u32_at(tail, i + 16) as u64);
        let at = tail_at + i as u64;
        let zip64 = size == 0xFFFF_FFFF || offset == 0xFFFF_FFFF || u16_at(tail, i + 10) == 0xFFFF;
        if zip64 {
            // The zip64 records sit between the directory and this record: the locator right
            // before it says so.
            i >= ZIP64_LOCATOR_LEN as usize
                && u32_at(tail, i - ZIP64_LOCATOR_LEN as usize) == ZIP64_LOCATOR_SIG
        } else {
            offset.checked_add(size) == Some(at)
        }
    })
}

/// Where the central directory is, from the end record (and its zip64 record).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EndRecord {
    pub entries: u64,
    pub cd_offset: u64,
    pub cd_size: u64,
    /// Byte of the file where the end record starts.
    pub at: u64,
}

impl EndRecord {
    /// Parse the end record at `tail[e..]` (`tail` starts at byte `tail_at` of a `len`-byte
    /// file). `read_at(offset, n)` fetches other bytes of the file (the zip64 record).
    pub fn parse(
        tail: &[u8],
        tail_at: u64,
        e: usize,
        len: u64,
        read_at: impl Fn(u64, u64) -> ZResult<Vec<u8>>,
    ) -> ZResult<EndRecord> {
        let (disk, cd_disk) = (u16_at(tail, e + 4), u16_at(tail, e + 6));
        let (on_disk, mut entries) = (u16_at(tail, e + 8) as u64, u16_at(tail, e + 10) as u64);
        let mut cd_size = u32_at(tail, e + 12) as u64;
        let mut cd_offset = u32_at(tail, e + 16) as u64;
        let at = tail_at + e as u64;
        let zip64 = entries == 0xFFFF || cd_size == 0xFFFF_FFFF || cd_offset == 0xFFFF_FFFF;
        if !zip64 && (disk != 0 || cd_disk != 0 || on_disk != entries) {
            return Err(multi_disk());
        }
        if zip64 {
            if at < ZIP64_LOCATOR_LEN {
                return Err("zip64 sizes without a zip64 locator".into());
            }
            let loc_at = at - ZIP64_LOCATOR_LEN;
            let loc = match loc_at.checked_sub(tail_at) {
                Some(i) => tail[i as usize..(i + ZIP64_LOCATOR_LEN) as usize].to_vec(),
                None => read_at(loc_at, ZIP64_LOCATOR_LEN)?,
            };
            if u32_at(&loc, 0) != ZIP64_LOCATOR_SIG {
                return Err("zip64 sizes without a zip64 locator".into());
            }
            // Disk of the zip64 record, and the number of disks (Info-ZIP and Python write 1).
            if u32_at(&loc, 4) != 0 || u32_at(&loc, 16) > 1 {
                return Err(multi_disk());
            }
            let rec_at = u64_at(&loc, 8);
            if rec_at
                .checked_add(ZIP64_EOCD_LEN)
                .is_none_or(|x| x > loc_at)
            {
                return Err(format!(
                    "zip64 end record at byte {rec_at} is not before its locator (byte {loc_at})"
                ));
            }
            let rec = read_at(rec_at, ZIP64_EOCD_LEN)?;
            if u32_at(&rec, 0) != ZIP64_EOCD_SIG {
                return Err("bad zip64 end-of-central-directory record".into());
            }
            if u32_at(&rec, 16) != 0
                || u32_at(&rec, 20) != 0
                || u64_at(&rec, 24) != u64_at(&rec, 32)
            {
                return Err(multi_disk());
            }
            entries = u64_at(&rec, 32);
            cd_size = u64_at(&rec, 40);
            cd_offset = u64_at(&rec, 48);
        }
        if cd_offset
            .checked_add(cd_size)
            .is_none_or(|x| x > len.min(at))
        {
            return Err(format!(
                "central directory at byte {cd_offset} (+{cd_size}) outside the {len}-byte file or past its end record"
            ));
        }
        if entries > cd_size / CENTRAL_FIXED {
            return Err(format!(
                "{entries} members claimed in a {cd_size}-byte central directory"
            ));
        }
        Ok(EndRecord {
            entries,
            cd_offset,
            cd_size,
            at,
        })
    }
}

fn multi_disk() -> String {
    "a multi-disk (split) archive: join its parts into one file first (zip -s 0)".into()
}

/// Zip64 extended information (id 1): the 64-bit values of the fields stored as 0xFFFFFFFF, in
/// the order size, compressed, local offset (`local` only in a central-directory entry).
pub fn zip64_extra(
    mut x: &[u8],
    size: &mut u64,
    compressed: &mut u64,
    mut local: Option<&mut u64>,
) -> ZResult<()> {
    while x.len() >= 4 {
        let (id, n) = (u16_at(x, 0), u16_at(x, 2) as usize);
        if 4 + n > x.len() {
            return Err("corrupt extra field".into());
        }
        if id == 1 {
            let mut f = &x[4..4 + n];
            let mut take = |v: &mut u64| -> ZResult<()> {
                if *v == 0xFFFF_FFFF {
                    if f.len() < 8 {
                        return Err("short zip64 field".into());
                    }
                    *v = u64_at(f, 0);
                    f = &f[8..];
                }
                Ok(())
            };
            take(size)?;
            take(compressed)?;
            if let Some(l) = local.as_deref_mut() {
                take(l)?;
            }
        }
        x = &x[4 + n..];
    }
    Ok(())
}

/// Does an extra field hold a zip64 record (its data descriptor then has 64-bit sizes)?
pub fn has_zip64(mut x: &[u8]) -> bool {
    while x.len() >= 4 {
        let (id, n) = (u16_at(x, 0), u16_at(x, 2) as usize);
        if id == 1 {
            return true;
        }
        if 4 + n > x.len() {
            return false;
        }
        x = &x[4 + n..];
    }
    false
}

/// One member's place as the central directory gives it: its local header's offset and the
/// least its record can span (fixed header, the name, the compressed data).
#[derive(Debug, Clone, Copy)]
pub struct Extent {
    pub local: u64,
    pub name_len: u64,
    pub compressed: u64,
}

impl Extent {
    fn end(&self) -> u64 {
        self.local
            .saturating_add(LOCAL_FIXED + self.name_len)
            .saturating_add(self.compressed)
    }
}

/// Members may not share bytes with one another or with the central directory (at
/// `cd_offset`): an archive of many entries pointing at one compressed member would inflate it
/// once per entry, a cost that grows with the entries, not the file. `name(i)` names member i
/// in the error. O(n log n), no reads.
pub fn check_extents(
    extents: &[Extent],
    cd_offset: u64,
    name: impl Fn(usize) -> String,
) -> ZResult<()> {
    let mut order: Vec<u32> = (0..extents.len() as u32).collect();
    order.sort_unstable_by_key(|&i| extents[i as usize].local);
    for w in order.windows(2) {
        let (a, b) = (&extents[w[0] as usize], &extents[w[1] as usize]);
        if a.end() > b.local {
            return Err(format!(
                "members {} and {} overlap (bytes {}..{} and from {}): a zip whose entries share data is refused (each would be inflated again)",
                name(w[0] as usize),
                name(w[1] as usize),
                a.local,
                a.end(),
                b.local
            ));
        }
    }
    if let Some(&i) = order.last() {
        let e = &extents[i as usize];
        if e.end() > cd_offset {
            return Err(format!(
                "member {} (bytes {}..{}) runs into the central directory at byte {cd_offset}",
                name(i as usize),
                e.local,
                e.end()
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn eocd(entries: u16, size: u32, offset: u32, comment: &[u8]) -> Vec<u8> {
        let mut v = EOCD_SIG.to_le_bytes().to_vec();
        v.extend([0u8; 4]);
        v.extend(entries.to_le_bytes());
        v.extend(entries.to_le_bytes());
        v.extend(size.to_le_bytes());
        v.extend(offset.to_le_bytes());
        v.extend((comment.len() as u16).to_le_bytes());
        v.extend(comment);
        v
    }

    #[test]
    fn the_end_record_at_the_end_or_before_appended_bytes() {
        // 100 bytes of members and directory, then the record with a comment.
        let mut f = vec![0u8; 100];
        f.extend(eocd(2, 92, 8, b"hi"));
        assert_eq!(find_end(&f, 0), Some(100));
        // Appended garbage: found only because its directory ends where it starts.
        let mut g = f.clone();
        g.extend(b"garbage after the end record");
        assert_eq!(find_end(&g, 0), Some(100));
        let r = EndRecord::parse(&g, 0, 100, g.len() as u64, |_, _| Err("no".into())).unwrap();
        assert_eq!((r.entries, r.cd_offset, r.cd_size, r.at), (2, 8, 92, 100));
        // A stray signature whose directory does not end at it is no record.
        let mut h = vec![0u8; 100];
        h.extend(eocd(2, 10, 8, b""));
        h.extend(b"tail");
        assert_eq!(find_end(&h, 0), None);
    }

    #[test]
    fn multi_disk_archives_are_refused() {
        let mut f = vec![0u8; 100];
        let mut r = eocd(2, 92, 8, b"");
        r[4] = 1; // this disk's number
        f.extend(r);
        let e = EndRecord::parse(&f, 0, 100, f.len() as u64, |_, _| Err("no".into()));
        assert!(e.unwrap_err().contains("multi-disk"));
    }

    #[test]
    fn overlapping_members_are_refused() {
        let ok = [
            Extent {
                local: 0,
                name_len: 10,
                compressed: 60,
            },
            Extent {
                local: 100,
                name_len: 10,
                compressed: 60,
            },
        ];
        let name = |i: usize| format!("m{i}");
        assert!(check_extents(&ok, 200, name).is_ok());
        assert!(check_extents(&ok, 150, name)
            .unwrap_err()
            .contains("m1 (bytes 100..200) runs into the central directory"));
        let bomb = [ok[0], ok[1], ok[0]];
        let e = check_extents(&bomb, 200, name).unwrap_err();
        assert!(e.contains("members m0 and m2 overlap"), "{e}");
    }

    #[test]
    fn zip64_fields_in_order() {
        let mut x = vec![1u8, 0, 16, 0];
        x.extend(7u64.to_le_bytes());
        x.extend(9u64.to_le_bytes());
        let (mut size, mut comp, mut local) = (0xFFFF_FFFFu64, 5u64, 0xFFFF_FFFFu64);
        zip64_extra(&x, &mut size, &mut comp, Some(&mut local)).unwrap();
        assert_eq!((size, comp, local), (7, 5, 9));
        assert!(has_zip64(&x));
        assert!(zip64_extra(&[1, 0, 8, 0, 1], &mut 0, &mut 0, None).is_err());
    }
}
