//! XCDR1 little-endian encoding of the ROS 2 messages we write (JointState, Image for depth,
//! our Annotation).
//! Alignment counts from after the 4-byte encapsulation header, as ROS 2 does.

use crate::error::{Error, Result};

pub struct Writer {
    buf: Vec<u8>,
}

impl Default for Writer {
    fn default() -> Self {
        Self::new()
    }
}

impl Writer {
    pub fn new() -> Self {
        Writer {
            buf: vec![0x00, 0x01, 0x00, 0x00],
        }
    }
    fn align(&mut self, n: usize) {
        while !(self.buf.len() - 4).is_multiple_of(n) {
            self.buf.push(0);
        }
    }
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend(v.to_le_bytes());
    }
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend(v.to_le_bytes());
    }
    pub fn i64(&mut self, v: i64) {
        self.align(8);
        self.buf.extend(v.to_le_bytes());
    }
    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend(s.as_bytes());
        self.buf.push(0);
    }
    pub fn strings(&mut self, v: &[String]) {
        self.u32(v.len() as u32);
        for s in v {
            self.string(s);
        }
    }
    pub fn f64s(&mut self, v: &[f64]) {
        self.u32(v.len() as u32);
        if !v.is_empty() {
            self.align(8);
        }
        for x in v {
            self.buf.extend(x.to_le_bytes());
        }
    }
    pub fn f32s(&mut self, v: &[f32]) {
        self.u32(v.len() as u32);
        for x in v {
            self.buf.extend(x.to_le_bytes());
        }
    }
    /// `std_msgs/Header` with a nominal stamp.
    pub fn header(&mut self, ns: u64, frame_id: &str) {
        self.i32((ns / 1_000_000_000) as i32);
        self.u32((ns % 1_000_000_000) as u32);
        self.string(frame_id);
    }
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

pub struct Reader<'a> {
    b: &'a [u8],
    i: usize,
}

impl<'a> Reader<'a> {
    pub fn new(b: &'a [u8]) -> Result<Self> {
        if b.len() < 4 || b[..2] != [0x00, 0x01] {
            return Err(Error::msg("not little-endian CDR"));
        }
        Ok(Reader { b, i: 4 })
    }
    fn align(&mut self, n: usize) {
        while !(self.i - 4).is_multiple_of(n) {
            self.i += 1;
        }
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self
            .i
            .checked_add(n)
            .filter(|&e| e <= self.b.len())
            .ok_or_else(|| Error::msg("CDR message truncated"))?;
        let s = &self.b[self.i..end];
        self.i = end;
        Ok(s)
    }
    pub fn u32(&mut self) -> Result<u32> {
        self.align(4);
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    pub fn i32(&mut self) -> Result<i32> {
        Ok(self.u32()? as i32)
    }
    pub fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    /// A `uint8[]` sequence, borrowed.
    pub fn bytes(&mut self) -> Result<&'a [u8]> {
        let n = self.count(1)?;
        self.take(n)
    }
    pub fn i64(&mut self) -> Result<i64> {
        self.align(8);
        Ok(i64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    pub fn string(&mut self) -> Result<String> {
        let n = self.u32()? as usize;
        let s = self.take(n)?;
        let s = s.strip_suffix(&[0]).unwrap_or(s);
        String::from_utf8(s.to_vec()).map_err(|_| Error::msg("CDR string is not UTF-8"))
    }
    /// A sequence count, checked against the bytes left (each element takes at least `min` bytes).
    fn count(&mut self, min: usize) -> Result<usize> {
        let n = self.u32()? as usize;
        if n.saturating_mul(min) > self.b.len() - self.i {
            return Err(Error::msg("CDR sequence longer than the message"));
        }
        Ok(n)
    }
    pub fn strings(&mut self) -> Result<Vec<String>> {
        let n = self.count(4)?;
        (0..n).map(|_| self.string()).collect()
    }
    pub fn f64s(&mut self) -> Result<Vec<f64>> {
        let n = self.count(8)?;
        if n > 0 {
            self.align(8);
        }
        Ok(self
            .take(n * 8)?
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect())
    }
    pub fn f32s(&mut self) -> Result<Vec<f32>> {
        let n = self.count(4)?;
        Ok(self
            .take(n * 4)?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect())
    }
    pub fn header(&mut self) -> Result<(u64, String)> {
        let sec = self.i32()? as i64;
        let ns = self.u32()? as i64;
        let frame = self.string()?;
        Ok(((sec * 1_000_000_000 + ns) as u64, frame))
    }
}

/// Everything of a `sensor_msgs/msg/Image` before its pixels (the `data` length included): the
/// pixels follow as they are, so the message is built around them without a copy.
pub fn image_head(
    ns: u64,
    frame_id: &str,
    h: u32,
    w: u32,
    encoding: &str,
    step: u32,
    len: usize,
) -> Vec<u8> {
    let mut m = Writer::new();
    m.header(ns, frame_id);
    m.u32(h);
    m.u32(w);
    m.string(encoding);
    m.u8(0); // is_bigendian
    m.u32(step);
    m.u32(len as u32);
    m.finish()
}

/// A decoded `sensor_msgs/msg/Image` (the pixels borrowed).
#[derive(Debug)]
pub struct Image<'a> {
    pub stamp_ns: u64,
    pub frame_id: String,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub step: u32,
    pub data: &'a [u8],
}

pub fn read_image(data: &[u8]) -> Result<Image<'_>> {
    let mut r = Reader::new(data)?;
    let (stamp_ns, frame_id) = r.header()?;
    let (height, width) = (r.u32()?, r.u32()?);
    let encoding = r.string()?;
    let _big_endian = r.u8()?;
    let step = r.u32()?;
    Ok(Image {
        stamp_ns,
        frame_id,
        height,
        width,
        encoding,
        step,
        data: r.bytes()?,
    })
}

/// `sensor_msgs/msg/JointState` with names and positions only.
pub fn joint_state(ns: u64, names: &[String], values: &[f64]) -> Vec<u8> {
    let mut w = Writer::new();
    w.header(ns, "world");
    w.strings(names);
    w.f64s(values);
    w.f64s(&[]);
    w.f64s(&[]);
    w.finish()
}

pub fn read_joint_state(data: &[u8]) -> Result<(Vec<String>, Vec<f64>)> {
    let mut r = Reader::new(data)?;
    r.header()?;
    let names = r.strings()?;
    let pos = r.f64s()?;
    if names.len() != pos.len() {
        return Err(Error::msg(format!(
            "JointState has {} names but {} positions",
            names.len(),
            pos.len()
        )));
    }
    Ok((names, pos))
}

/// The fields of a `calvin_msgs/msg/Annotation`, in order.
#[derive(Debug, Clone, PartialEq)]
pub struct AnnotationMsg {
    pub stamp_ns: u64,
    pub split: String,
    pub lang_folder: String,
    pub index: i64,
    pub task: String,
    pub task_id: i32,
    pub instruction: String,
    pub start: i64,
    pub end: i64,
    pub embedding: Vec<f32>,
}

pub fn read_annotation(data: &[u8]) -> Result<AnnotationMsg> {
    let mut r = Reader::new(data)?;
    let (stamp_ns, _) = r.header()?;
    Ok(AnnotationMsg {
        stamp_ns,
        split: r.string()?,
        lang_folder: r.string()?,
        index: r.i64()?,
        task: r.string()?,
        task_id: r.i32()?,
        instruction: r.string()?,
        start: r.i64()?,
        end: r.i64()?,
        embedding: r.f32s()?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn joint_state_round_trips_and_aligns_like_ros2() {
        let names = vec!["tcp_pos_x".to_string(), "g".to_string()];
        let b = joint_state(1_500_000_000, &names, &[0.25, -1.0]);
        // header(4) sec nsec frame_id"world\0"(4+6) pad(2) | names: count, "tcp_pos_x\0", "g\0"
        assert_eq!(&b[..12], &[0, 1, 0, 0, 1, 0, 0, 0, 0x00, 0x65, 0xcd, 0x1d]);
        let (n, v) = read_joint_state(&b).unwrap();
        assert_eq!((n, v), (names, vec![0.25, -1.0]));
        assert!(read_joint_state(&b[..b.len() - 20]).is_err());
    }
}
