//! TFRecord framing (tensorflow/core/lib/io/record_writer.cc): each record is
//! `u64 length (LE) | u32 masked_crc32c(length bytes) | data | u32 masked_crc32c(data)`.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{IoContext, Result};

/// TensorFlow's `crc32c::Mask`: rotate right by 15 bits and add a constant, so that a CRC of
/// data holding CRCs is not degenerate.
pub fn masked_crc(data: &[u8]) -> u32 {
    let c = crc32c::crc32c(data);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One record's framing before and after its data.
pub fn frame(data: &[u8]) -> ([u8; 12], [u8; 4]) {
    let len = (data.len() as u64).to_le_bytes();
    let mut head = [0u8; 12];
    head[..8].copy_from_slice(&len);
    head[8..].copy_from_slice(&masked_crc(&len).to_le_bytes());
    (head, masked_crc(data).to_le_bytes())
}

/// A TFRecord file being written (under its temporary name until [`Writer::finish`]).
pub struct Writer {
    tmp: PathBuf,
    file: std::io::BufWriter<crate::sink::output::WriteBehind>,
    pub records: u64,
    pub bytes: u64,
}

impl Writer {
    /// A new file whose temporary name is made from `path` (its final name is given at the end).
    pub fn create(path: &Path) -> Result<Writer> {
        let tmp = crate::sink::temp_name(path);
        let f = crate::sink::output::WriteBehind::new(crate::fsx::create_new(&tmp)?);
        let file = std::io::BufWriter::with_capacity(1 << 20, f);
        Ok(Writer {
            tmp,
            file,
            records: 0,
            bytes: 0,
        })
    }

    pub fn push(&mut self, data: &[u8]) -> Result<()> {
        let (head, tail) = frame(data);
        self.file.write_all(&head).at(&self.tmp)?;
        self.file.write_all(data).at(&self.tmp)?;
        self.file.write_all(&tail).at(&self.tmp)?;
        self.records += 1;
        self.bytes += (head.len() + data.len() + tail.len()) as u64;
        Ok(())
    }

    /// Flush and close; the file stays under its temporary name (returned, with its records and
    /// bytes) until the split's files are counted and named `-of-MMMMM`.
    pub fn close(self) -> Result<(PathBuf, u64, u64)> {
        let Writer {
            tmp,
            file,
            records,
            bytes,
        } = self;
        file.into_inner()
            .map_err(|e| e.into_error())
            .and_then(|f| f.finish())
            .at(&tmp)?;
        Ok((tmp, records, bytes))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// CRC-32C's check value (RFC 3720, B.4: 32 bytes of zeros): Castagnoli's polynomial, not
    /// zip's CRC-32.
    #[test]
    fn crc_is_castagnolis() {
        assert_eq!(crc32c::crc32c(&[0u8; 32]), 0x8a91_36aa);
    }

    /// The bytes TensorFlow's `tf.io.TFRecordWriter` writes for one record `b"hello"`.
    #[test]
    fn a_record_is_framed_as_tensorflow_frames_it() {
        let (head, tail) = frame(b"hello");
        let mut got = head.to_vec();
        got.extend_from_slice(b"hello");
        got.extend_from_slice(&tail);
        let hex: String = got.iter().map(|x| format!("{x:02x}")).collect();
        assert_eq!(hex, "0500000000000000eab2043e68656c6c6fbb1f1c19");
    }
}
