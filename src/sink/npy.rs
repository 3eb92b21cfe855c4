//! `.npy` tensors written as they are produced: the header (shape known up front) first, then
//! rows; temporary name, renamed when the declared number of rows has been written.
//! (numpy reads v1.0 files with `np.load(path, mmap_mode='r')`.)

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use super::{temp_name, Written};
use crate::error::{Error, IoContext, Result};

pub struct NpyWriter {
    path: PathBuf,
    tmp: PathBuf,
    w: Option<BufWriter<File>>,
    rows: u64,
    want_rows: u64,
    row_len: u64,
}

/// numpy's v1.0 header for a C-order array of `descr` and `shape`, padded to 64 bytes.
pub fn header(descr: &str, shape: &[u64]) -> Vec<u8> {
    let dims = match shape.len() {
        1 => format!("{},", shape[0]),
        _ => shape
            .iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join(", "),
    };
    let mut h = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': ({dims}), }}");
    while !(10 + h.len() + 1).is_multiple_of(64) {
        h.push(' ');
    }
    h.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend((h.len() as u16).to_le_bytes());
    out.extend(h.as_bytes());
    out
}

impl NpyWriter {
    pub fn create(path: &Path, descr: &str, shape: &[u64]) -> Result<Self> {
        let tmp = temp_name(path);
        let mut w = BufWriter::with_capacity(1 << 20, crate::fsx::create_new(&tmp)?);
        w.write_all(&header(descr, shape)).at(&tmp)?;
        let row_len = shape[1..].iter().product::<u64>();
        Ok(NpyWriter {
            path: path.to_path_buf(),
            tmp,
            w: Some(w),
            rows: 0,
            want_rows: shape[0],
            row_len,
        })
    }

    pub fn push_f32(&mut self, row: &[f32]) -> Result<()> {
        debug_assert_eq!(row.len() as u64, self.row_len);
        self.push_values(row.iter().map(|x| x.to_le_bytes()))
    }

    pub fn push_f64(&mut self, row: &[f64]) -> Result<()> {
        debug_assert_eq!(row.len() as u64, self.row_len);
        self.push_values(row.iter().map(|x| x.to_le_bytes()))
    }

    fn push_values<const N: usize>(&mut self, vals: impl Iterator<Item = [u8; N]>) -> Result<()> {
        let w = self.w.as_mut().expect("open");
        for b in vals {
            w.write_all(&b).at(&self.tmp)?;
        }
        self.rows += 1;
        Ok(())
    }

    /// One row as raw little-endian bytes (a row copied from another file of the same dtype).
    pub fn push_bytes(&mut self, row: &[u8]) -> Result<()> {
        self.w
            .as_mut()
            .expect("open")
            .write_all(row)
            .at(&self.tmp)?;
        self.rows += 1;
        Ok(())
    }

    /// One row of int64 values.
    pub fn push_i64s(&mut self, row: &[i64]) -> Result<()> {
        debug_assert_eq!(row.len() as u64, self.row_len);
        self.push_values(row.iter().map(|x| x.to_le_bytes()))
    }

    pub fn push_i64(&mut self, v: i64) -> Result<()> {
        self.w
            .as_mut()
            .expect("open")
            .write_all(&v.to_le_bytes())
            .at(&self.tmp)?;
        self.rows += 1;
        Ok(())
    }

    pub fn finish(mut self) -> Result<Written> {
        if self.rows != self.want_rows {
            return Err(Error::new(
                &self.tmp,
                format!("wrote {} rows, declared {}", self.rows, self.want_rows),
            ));
        }
        // into_inner flushes the buffer and reports a failed write; the file closes on drop.
        self.w
            .take()
            .expect("open")
            .into_inner()
            .map_err(|e| Error::new(&self.tmp, e.to_string()))?;
        std::fs::rename(&self.tmp, &self.path).at(&self.path)?;
        let bytes = std::fs::metadata(&self.path).at(&self.path)?.len();
        Ok(Written {
            path: self.path.display().to_string(),
            rows: self.rows,
            bytes,
        })
    }
}

impl Drop for NpyWriter {
    fn drop(&mut self) {
        if self.w.is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}
