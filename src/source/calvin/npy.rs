//! The `.npy` format (v1-v3): a strict header parser and typed views of the data.
//!
//! Own parser rather than npyz's reader: a lying header must cost nothing. Header length is capped
//! at numpy's own limit (`max_header_size=10000`), shapes are multiplied with overflow checks, and
//! the data length is compared with the bytes actually present before anything is allocated.

use crate::error::{Error, Result};

/// numpy refuses headers longer than this by default (`numpy.lib.format`), and so do we.
pub const MAX_HEADER: usize = 10_000;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Header {
    /// numpy type string as written, e.g. `<f8`, `|u1`, `|O`.
    pub descr: String,
    pub fortran_order: bool,
    pub shape: Vec<u64>,
    /// Offset of the first data byte from the start of the file.
    pub data_offset: usize,
}

impl Header {
    /// Number of elements, or an error when the shape's product overflows.
    pub fn count(&self) -> Result<u64> {
        self.shape
            .iter()
            .try_fold(1u64, |acc, &d| acc.checked_mul(d))
            .ok_or_else(|| Error::msg(format!("npy header shape {:?} overflows", self.shape)))
    }

    /// Item size in bytes for the plain numeric dtypes we read.
    pub fn item_size(&self) -> Option<u64> {
        let d = self.descr.as_bytes();
        if d.len() < 3 || d[1] == b'O' {
            return None;
        }
        // Bytes, not str slicing: a non-ASCII descr must be None, not a panic (found by cargo-fuzz).
        std::str::from_utf8(&d[2..]).ok()?.parse().ok()
    }

    pub fn shape_str(&self) -> String {
        shape_str(&self.shape)
    }

    /// A C-ordered numeric table's layout, checked: (rows, bytes a row, bytes of the file) for
    /// a file of `file_len` bytes. Every product is checked (a header claiming `(N, 2**61, 8)`
    /// must not wrap), and the file must hold exactly the data the header claims: what numpy's
    /// `np.load(mmap_mode='r')` would accept.
    pub fn table_layout(&self, file_len: u64) -> std::result::Result<(u64, u64), String> {
        if self.fortran_order {
            return Err("Fortran-ordered: not a table this tool wrote".into());
        }
        let item = self
            .item_size()
            .ok_or_else(|| format!("dtype {:?} is not numeric", self.descr))?;
        let Some((&rows, rest)) = self.shape.split_first() else {
            return Err("a 0-d array, not a table".into());
        };
        let row = rest
            .iter()
            .try_fold(item, |acc, &d| acc.checked_mul(d))
            .ok_or_else(|| format!("shape {} overflows", self.shape_str()))?;
        let want = row
            .checked_mul(rows)
            .and_then(|d| d.checked_add(self.data_offset as u64))
            .ok_or_else(|| format!("shape {} overflows", self.shape_str()))?;
        if file_len != want {
            return Err(format!(
                "has {file_len} bytes, its header (shape {}, {}) says {want}: damaged",
                self.shape_str(),
                self.descr
            ));
        }
        Ok((rows, row))
    }
}

/// `(15,)`, `(200, 200, 3)`, `()`: numpy's own spelling.
pub fn shape_str(shape: &[u64]) -> String {
    match shape.len() {
        0 => "()".into(),
        1 => format!("({},)", shape[0]),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// How many leading bytes are needed to parse the header (magic + version + length field).
pub const PREAMBLE: usize = 12;

/// Bytes the whole header occupies, from the first 12 bytes of the file.
pub fn header_len_from_preamble(buf: &[u8]) -> Result<usize> {
    if buf.len() < 10 || &buf[..6] != b"\x93NUMPY" {
        return Err(Error::msg("not an npy file (bad magic)"));
    }
    let (len, start) = match buf[6] {
        1 => (u16::from_le_bytes([buf[8], buf[9]]) as usize, 10),
        2 | 3 => {
            if buf.len() < 12 {
                return Err(Error::msg("npy header truncated"));
            }
            (
                u32::from_le_bytes([buf[8], buf[9], buf[10], buf[11]]) as usize,
                12,
            )
        }
        v => return Err(Error::msg(format!("unsupported npy version {v}"))),
    };
    if len > MAX_HEADER {
        return Err(Error::msg(format!(
            "npy header length {len} exceeds numpy's limit of {MAX_HEADER} bytes"
        )));
    }
    Ok(start + len)
}

/// Headers this thread parsed, by their bytes (preamble included), most recent last.
///
/// Every frame of a dataset repeats the same few headers, which numpy writes byte for byte the
/// same for one dtype and shape: with this, a state-only frame's four parses (~300 ns each, a
/// tenth of what the convert does beyond inflating) become four compares. Only headers that
/// parsed are kept, and only equal bytes hit, so the result is the parse's own.
const SEEN_HEADERS: usize = 16;
/// numpy pads headers to 64 bytes (a 10-d shape still fits 128); longer ones are parsed each time.
const SEEN_HEADER_BYTES: usize = 256;

thread_local! {
    static SEEN: std::cell::RefCell<Vec<(Vec<u8>, Header)>> = const { std::cell::RefCell::new(Vec::new()) };
}

pub fn parse_header(buf: &[u8]) -> Result<Header> {
    let end = header_len_from_preamble(buf)?;
    if buf.len() < end {
        return Err(Error::msg(format!(
            "npy header truncated ({} of {end} bytes)",
            buf.len()
        )));
    }
    let bytes = &buf[..end];
    if end > SEEN_HEADER_BYTES {
        return parse_text(buf, end);
    }
    if let Some(h) = SEEN.with_borrow(|seen| {
        seen.iter()
            .rev()
            .find(|(b, _)| b.as_slice() == bytes)
            .map(|(_, h)| h.clone())
    }) {
        return Ok(h);
    }
    let h = parse_text(buf, end)?;
    SEEN.with_borrow_mut(|seen| {
        if seen.len() == SEEN_HEADERS {
            seen.remove(0);
        }
        seen.push((bytes.to_vec(), h.clone()));
    });
    Ok(h)
}

/// The header dict of `buf[..end]` (`end` from [`header_len_from_preamble`]), parsed.
fn parse_text(buf: &[u8], end: usize) -> Result<Header> {
    let start = if buf[6] == 1 { 10 } else { 12 };
    let text = std::str::from_utf8(&buf[start..end])
        .map_err(|_| Error::msg("npy header is not valid text"))?;
    let mut p = DictParser { s: text, i: 0 };
    let (descr, fortran_order, shape) = p
        .parse()
        .map_err(|e| Error::msg(format!("bad npy header {:?}: {e}", text.trim_end())))?;
    Ok(Header {
        descr,
        fortran_order,
        shape,
        data_offset: end,
    })
}

/// Parser for the one Python dict literal numpy writes: `{'descr': '<f8', 'fortran_order':
/// False, 'shape': (15,), }`. Structured dtypes (a list as descr) are rejected.
/// It borrows its keys and words from the header text (already checked to be UTF-8) rather than
/// allocating them: it runs four times a frame.
struct DictParser<'a> {
    s: &'a str,
    i: usize,
}

impl<'a> DictParser<'a> {
    fn bytes(&self) -> &'a [u8] {
        self.s.as_bytes()
    }
    fn ws(&mut self) {
        let b = self.bytes();
        while self.i < b.len() && b[self.i].is_ascii_whitespace() {
            self.i += 1;
        }
    }
    fn eat(&mut self, c: u8) -> std::result::Result<(), String> {
        self.ws();
        if self.bytes().get(self.i) == Some(&c) {
            self.i += 1;
            Ok(())
        } else {
            Err(format!("expected '{}' at {}", c as char, self.i))
        }
    }
    fn peek(&mut self) -> Option<u8> {
        self.ws();
        self.bytes().get(self.i).copied()
    }
    fn string(&mut self) -> std::result::Result<&'a str, String> {
        self.ws();
        let b = self.bytes();
        let q = *b.get(self.i).ok_or("unexpected end")?;
        if q != b'\'' && q != b'"' {
            return Err(format!("expected a string at {}", self.i));
        }
        self.i += 1;
        let st = self.i;
        while self.i < b.len() && b[self.i] != q {
            self.i += 1;
        }
        if self.i >= b.len() {
            return Err("unterminated string".into());
        }
        // Both ends are ASCII quotes, so the slice falls on character boundaries.
        let out = &self.s[st..self.i];
        self.i += 1;
        Ok(out)
    }
    fn word(&mut self) -> &'a str {
        self.ws();
        let b = self.bytes();
        let st = self.i;
        while self.i < b.len() && b[self.i].is_ascii_alphanumeric() {
            self.i += 1;
        }
        // Only ASCII bytes were passed over: a character boundary.
        &self.s[st..self.i]
    }
    fn parse(&mut self) -> std::result::Result<(String, bool, Vec<u64>), String> {
        let (mut descr, mut fortran, mut shape) = (None, None, None);
        self.eat(b'{')?;
        loop {
            if self.peek() == Some(b'}') {
                break;
            }
            let key = self.string()?;
            self.eat(b':')?;
            match key {
                "descr" => {
                    if self.peek() == Some(b'[') {
                        return Err("structured dtypes are not supported".into());
                    }
                    descr = Some(self.string()?.to_string())
                }
                "fortran_order" => {
                    fortran = Some(match self.word() {
                        "True" => true,
                        "False" => false,
                        w => return Err(format!("fortran_order {w:?}")),
                    })
                }
                "shape" => {
                    self.eat(b'(')?;
                    let mut dims = Vec::with_capacity(4);
                    while self.peek() != Some(b')') {
                        let w = self.word();
                        let w = w.strip_suffix('L').unwrap_or(w);
                        dims.push(
                            w.parse::<u64>()
                                .map_err(|_| format!("bad dimension {w:?}"))?,
                        );
                        if dims.len() > 32 {
                            return Err("more than 32 dimensions".into());
                        }
                        if self.peek() == Some(b',') {
                            self.i += 1;
                        }
                    }
                    self.eat(b')')?;
                    shape = Some(dims)
                }
                k => return Err(format!("unknown key {k:?}")),
            }
            if self.peek() == Some(b',') {
                self.i += 1;
            }
        }
        self.eat(b'}')?;
        Ok((
            descr.ok_or("no descr")?,
            fortran.ok_or("no fortran_order")?,
            shape.ok_or("no shape")?,
        ))
    }
}

/// A parsed `.npy` held in memory: header plus the data bytes that follow it.
pub struct Npy<'a> {
    pub header: Header,
    pub data: &'a [u8],
}

impl<'a> Npy<'a> {
    pub fn parse(buf: &'a [u8]) -> Result<Self> {
        let header = parse_header(buf)?;
        let data = &buf[header.data_offset..];
        Ok(Npy { header, data })
    }

    /// Check dtype family and that exactly `count * itemsize` bytes are present.
    fn plain(&self, allowed: &[&str]) -> Result<&'a [u8]> {
        let h = &self.header;
        if !allowed.contains(&h.descr.as_str()) {
            return Err(Error::msg(format!(
                "dtype '{}', expected {}",
                h.descr,
                allowed
                    .iter()
                    .map(|d| format!("'{d}'"))
                    .collect::<Vec<_>>()
                    .join(" or ")
            )));
        }
        if h.fortran_order && h.shape.len() > 1 {
            return Err(Error::msg("fortran_order arrays are not supported"));
        }
        let want = h
            .count()?
            .checked_mul(h.item_size().unwrap_or(1))
            .ok_or_else(|| Error::msg("npy data size overflows"))?;
        if (self.data.len() as u64) < want {
            return Err(Error::msg(format!(
                "npy data truncated: header {} {} needs {want} bytes, file has {}",
                h.descr,
                h.shape_str(),
                self.data.len()
            )));
        }
        Ok(&self.data[..want as usize])
    }

    /// Float data as f64: `<f8` as is, `<f4` widened (exact).
    pub fn to_f64(&self) -> Result<Vec<f64>> {
        let bytes = self.plain(&["<f8", "<f4"])?;
        Ok(if self.header.descr == "<f8" {
            bytes
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect()
        } else {
            bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect()
        })
    }

    /// [`Npy::to_f64`] into a slice of exactly the array's length, without allocating.
    pub fn fill_f64(&self, out: &mut [f64]) -> Result<()> {
        let bytes = self.plain(&["<f8", "<f4"])?;
        let item = if self.header.descr == "<f8" { 8 } else { 4 };
        if bytes.len() != out.len() * item {
            return Err(Error::msg(format!(
                "{} values, expected {}",
                bytes.len() / item,
                out.len()
            )));
        }
        if item == 8 {
            for (o, c) in out.iter_mut().zip(bytes.chunks_exact(8)) {
                *o = f64::from_le_bytes(c.try_into().unwrap());
            }
        } else {
            for (o, c) in out.iter_mut().zip(bytes.chunks_exact(4)) {
                *o = f32::from_le_bytes(c.try_into().unwrap()) as f64;
            }
        }
        Ok(())
    }

    pub fn to_f32(&self) -> Result<Vec<f32>> {
        let bytes = self.plain(&["<f4"])?;
        Ok(bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect())
    }

    pub fn to_i64(&self) -> Result<Vec<i64>> {
        let bytes = self.plain(&["<i8", "<i4"])?;
        Ok(if self.header.descr == "<i8" {
            bytes
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                .collect()
        } else {
            bytes
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().unwrap()) as i64)
                .collect()
        })
    }

    pub fn to_u8(&self) -> Result<&'a [u8]> {
        self.plain(&["|u1"])
    }

    /// The pickle body of a 0-d object array (`np.save(..., allow_pickle=True)` of a dict).
    pub fn pickle_body(&self) -> Result<&'a [u8]> {
        if self.header.descr != "|O" {
            return Err(Error::msg(format!(
                "dtype '{}', expected a pickled object array ('|O')",
                self.header.descr
            )));
        }
        Ok(self.data)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A v1.0 npy as numpy writes it (our writer's header, which numpy reads back in the tests).
    fn npy(descr: &str, shape: &[u64], data: &[u8]) -> Vec<u8> {
        let mut v = crate::sink::npy::header(descr, shape);
        v.extend(data);
        v
    }

    #[test]
    fn parses_numpy_header_and_data() {
        let data: Vec<u8> = [1.5f64, -2.0]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let buf = npy("<f8", &[2], &data);
        let n = Npy::parse(&buf).unwrap();
        assert_eq!(n.header.shape, vec![2]);
        assert_eq!(n.to_f64().unwrap(), vec![1.5, -2.0]);
        assert_eq!(n.header.shape_str(), "(2,)");
    }

    #[test]
    fn lying_shape_is_an_error_not_an_allocation() {
        let buf = npy("<f8", &[4_000_000_000, 4_000_000_000], &[0u8; 16]);
        let n = Npy::parse(&buf).unwrap();
        let e = n.to_f64().unwrap_err().to_string();
        assert!(e.contains("overflows") || e.contains("truncated"), "{e}");
        let buf = npy("<f8", &[1000000000], &[0; 8]);
        let e = Npy::parse(&buf).unwrap().to_f64().unwrap_err().to_string();
        assert!(e.contains("needs 8000000000 bytes, file has 8"), "{e}");
    }

    #[test]
    fn header_length_over_numpy_limit_is_refused() {
        let mut v = b"\x93NUMPY\x02\x00".to_vec();
        v.extend(u32::MAX.to_le_bytes());
        let e = parse_header(&v).unwrap_err().to_string();
        assert!(e.contains("exceeds numpy's limit"), "{e}");
    }

    /// The per-thread cache of parsed headers answers only for the very same bytes: a header
    /// of the same length with one other digit, a damaged copy of a cached one, and more
    /// distinct headers than it keeps all parse as they would without it.
    #[test]
    fn seen_headers_answer_only_for_the_same_bytes() {
        let a = npy("<f8", &[15], &[0; 120]);
        let b = npy("<f8", &[16], &[0; 128]);
        assert_eq!(a[..10], b[..10], "same preamble: same header length");
        assert_eq!(parse_header(&a).unwrap().shape, vec![15]);
        // It is the cache answering from here: `a`'s header bytes are kept.
        let kept = |buf: &[u8], data: usize| {
            SEEN.with_borrow(|s| {
                s.iter()
                    .any(|(k, _)| k.as_slice() == &buf[..buf.len() - data])
            })
        };
        assert!(kept(&a, 120), "a parsed header is kept");
        assert_eq!(parse_header(&b).unwrap().shape, vec![16]);
        assert!(kept(&b, 128));
        assert_eq!(parse_header(&a).unwrap().shape, vec![15]);
        let mut bad = a.clone();
        let at = bad.iter().position(|&c| c == b'(').unwrap();
        bad[at] = b'[';
        let e = parse_header(&bad).unwrap_err().to_string();
        assert!(e.contains("expected '('"), "{e}");
        assert_eq!(parse_header(&a).unwrap().shape, vec![15]);
        for n in 0..(2 * SEEN_HEADERS as u64) {
            let h = parse_header(&npy("<f4", &[n, 3], &[])).unwrap();
            assert_eq!((h.descr.as_str(), h.shape), ("<f4", vec![n, 3]));
        }
        assert!(SEEN.with_borrow(|s| s.len()) <= SEEN_HEADERS);
        let h = parse_header(&b).unwrap();
        assert_eq!(
            (h.descr.as_str(), h.shape, h.data_offset),
            ("<f8", vec![16], b.len() - 128)
        );
    }

    #[test]
    fn wrong_dtype_names_both() {
        let buf = npy("|u1", &[2], &[1, 2]);
        let e = Npy::parse(&buf).unwrap().to_f64().unwrap_err().to_string();
        assert_eq!(e, "dtype '|u1', expected '<f8' or '<f4'");
    }
}

#[cfg(test)]
mod fuzz_findings {
    /// cargo-fuzz (npy target): a descr of `|τn8` panicked slicing inside a UTF-8 character.
    #[test]
    fn a_non_ascii_descr_is_an_error_not_a_panic() {
        let h = super::Header {
            descr: "|τn8".into(),
            fortran_order: false,
            shape: vec![1],
            data_offset: 0,
        };
        assert_eq!(h.item_size(), None);
    }
}
