//! An `episode_%07d.npz` written from members as another npz stores them: their compressed
//! bytes and CRC-32s copied, never inflated or compressed again. A plain zip (no zip64: a CALVIN
//! frame is far below 4 GiB), members in the order given, fixed timestamps, so that the same
//! members always give the same bytes. numpy (Python's `zipfile`) reads it as it reads numpy's.

use crate::source::calvin::archive::RawMember;

const VERSION: u16 = 20;
/// 1980-01-01 00:00, the zip epoch.
const DATE: u16 = 0x21;

/// The zip holding `members`, whole.
pub fn write(members: &[RawMember]) -> Vec<u8> {
    let total: usize = members
        .iter()
        .map(|m| m.data.len() + 2 * m.name.len() + 80)
        .sum();
    let mut out = Vec::with_capacity(total + 22);
    let mut central = Vec::with_capacity(members.len() * 80);
    for m in members {
        let offset = out.len() as u32;
        let name = m.name.as_bytes();
        // Local header.
        out.extend(0x0403_4b50u32.to_le_bytes());
        out.extend(VERSION.to_le_bytes());
        out.extend(0u16.to_le_bytes()); // flags
        out.extend(m.method.to_le_bytes());
        out.extend(0u16.to_le_bytes()); // time
        out.extend(DATE.to_le_bytes());
        out.extend(m.crc.to_le_bytes());
        out.extend((m.data.len() as u32).to_le_bytes());
        out.extend((m.size as u32).to_le_bytes());
        out.extend((name.len() as u16).to_le_bytes());
        out.extend(0u16.to_le_bytes()); // extra
        out.extend(name);
        out.extend(&m.data);
        // Its central-directory record.
        central.extend(0x0201_4b50u32.to_le_bytes());
        central.extend((0x0300 | VERSION).to_le_bytes()); // made by: unix
        central.extend(VERSION.to_le_bytes());
        central.extend(0u16.to_le_bytes());
        central.extend(m.method.to_le_bytes());
        central.extend(0u16.to_le_bytes());
        central.extend(DATE.to_le_bytes());
        central.extend(m.crc.to_le_bytes());
        central.extend((m.data.len() as u32).to_le_bytes());
        central.extend((m.size as u32).to_le_bytes());
        central.extend((name.len() as u16).to_le_bytes());
        central.extend([0u8; 8]); // extra, comment, disk, internal attributes
        central.extend((0o100644u32 << 16).to_le_bytes());
        central.extend(offset.to_le_bytes());
        central.extend(name);
    }
    let cd_offset = out.len() as u32;
    let n = members.len() as u16;
    out.extend(&central);
    out.extend(0x0605_4b50u32.to_le_bytes());
    out.extend([0u8; 4]); // disk numbers
    out.extend(n.to_le_bytes());
    out.extend(n.to_le_bytes());
    out.extend((central.len() as u32).to_le_bytes());
    out.extend(cd_offset.to_le_bytes());
    out.extend(0u16.to_le_bytes());
    out
}

/// Whether `members` fit a plain zip (every size and offset below 4 GiB).
pub fn fits(members: &[RawMember]) -> bool {
    members.len() < u16::MAX as usize
        && members
            .iter()
            .map(|m| m.data.len() as u64 + m.name.len() as u64 + 30)
            .sum::<u64>()
            < u32::MAX as u64 / 2
        && members.iter().all(|m| m.size < u32::MAX as u64)
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use crate::source::calvin::npz::{Npz, KEYS, STATE};

    /// A subset of a numpy-written frame, copied raw, reads back to the same member bytes.
    #[test]
    fn copied_members_read_back_equal() {
        let src = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("fixtures/mini_D/training/episode_0000070.npz");
        let npz = Npz::open(&src).unwrap();
        let names = ["rel_actions", "rgb_static", "robot_obs"];
        let raw = npz.raw_members(&names).unwrap();
        assert!(super::fits(&raw));
        let dir = crate::testing::tempdir().unwrap();
        let p = dir.path().join("episode_0000070.npz");
        std::fs::write(&p, super::write(&raw)).unwrap();
        let back = Npz::open(&p).unwrap();
        assert_eq!(back.keys(), names);
        let keys: Vec<_> = names
            .iter()
            .map(|n| *KEYS.iter().find(|k| k.name == *n).unwrap())
            .collect();
        assert_eq!(back.members(&keys).unwrap(), npz.members(&keys).unwrap());
        assert!(back.members(&STATE).is_err(), "scene_obs was left out");
    }
}
