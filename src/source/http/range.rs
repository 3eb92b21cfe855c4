//! What we parse of a server's answer to a range request ourselves: `Content-Range`
//! (RFC 9110 §14.4) and a `multipart/byteranges` body (§14.6, the answer to several ranges in
//! one request, as nginx and Apache give it). The client crate parses the rest of HTTP. Fuzzed (fuzz/fuzz_targets/
//! http_range.rs): any header text gives a value or an error, never a panic, and nothing here
//! allocates by what a header claims; the caller checks the range against the one it asked for
//! and reads at most that many bytes of the body.

/// `Content-Range: bytes FIRST-LAST/TOTAL` (TOTAL may be `*`), or the unsatisfied form
/// `bytes */TOTAL` (then `range` is `None`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ContentRange {
    /// Inclusive first and last byte.
    pub range: Option<(u64, u64)>,
    /// The representation's full length, when the server gave it.
    pub total: Option<u64>,
}

fn number(s: &str) -> Result<u64, String> {
    let s = s.trim_matches(|c| c == ' ' || c == '\t');
    if s.is_empty() || s.len() > 20 || !s.bytes().all(|b| b.is_ascii_digit()) {
        return Err(format!("{s:?} is not a byte count"));
    }
    s.parse().map_err(|_| format!("{s:?} is too large"))
}

/// Parse a `Content-Range` value.
pub fn parse_content_range(v: &str) -> Result<ContentRange, String> {
    let v = v.trim_matches(|c| c == ' ' || c == '\t');
    let rest = v
        .get(..6)
        .filter(|u| u.eq_ignore_ascii_case("bytes "))
        .map(|_| &v[6..])
        .ok_or_else(|| format!("Content-Range {v:?}: not in bytes"))?;
    let (range, total) = rest
        .split_once('/')
        .ok_or_else(|| format!("Content-Range {v:?}: no /length"))?;
    let total = match total.trim() {
        "*" => None,
        t => Some(number(t).map_err(|e| format!("Content-Range {v:?}: {e}"))?),
    };
    let range = match range.trim() {
        "*" => None,
        r => {
            let (a, b) = r
                .split_once('-')
                .ok_or_else(|| format!("Content-Range {v:?}: no first-last"))?;
            let (a, b) = (
                number(a).map_err(|e| format!("Content-Range {v:?}: {e}"))?,
                number(b).map_err(|e| format!("Content-Range {v:?}: {e}"))?,
            );
            if b < a || total.is_some_and(|t| b >= t) {
                return Err(format!("Content-Range {v:?}: an impossible range"));
            }
            Some((a, b))
        }
    };
    if range.is_none() && total.is_none() {
        return Err(format!("Content-Range {v:?}: neither a range nor a length"));
    }
    Ok(ContentRange { range, total })
}

/// The boundary of a `Content-Type: multipart/byteranges; boundary=...` (quoted or not);
/// `None` for another type.
pub fn byteranges_boundary(content_type: &str) -> Option<&str> {
    let mut parts = content_type.split(';');
    let kind = parts.next()?.trim();
    if !kind.eq_ignore_ascii_case("multipart/byteranges") {
        return None;
    }
    parts.find_map(|p| {
        let (k, v) = p.split_once('=')?;
        if !k.trim().eq_ignore_ascii_case("boundary") {
            return None;
        }
        let v = v.trim();
        let v = v
            .strip_prefix('"')
            .and_then(|x| x.strip_suffix('"'))
            .unwrap_or(v);
        // RFC 2046: 1 to 70 characters.
        (!v.is_empty() && v.len() <= 70).then_some(v)
    })
}

/// One part of a multipart/byteranges body: the file's bytes `first..=last` are
/// `body[data]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Part {
    pub first: u64,
    pub last: u64,
    pub data: std::ops::Range<usize>,
}

fn find(hay: &[u8], needle: &[u8], from: usize) -> Option<usize> {
    if needle.is_empty() || from > hay.len() {
        return None;
    }
    hay[from..]
        .windows(needle.len())
        .position(|w| w == needle)
        .map(|p| p + from)
}

/// The parts of a multipart/byteranges `body`. Each part's length comes from its own
/// Content-Range (never from searching its binary data for the boundary) and must lie inside
/// the body and be followed by the next delimiter: anything else is an error. Nothing is
/// allocated but the list of parts (at most one per 50 bytes of body).
pub fn parse_byteranges(body: &[u8], boundary: &str) -> Result<Vec<Part>, String> {
    let delim = format!("--{boundary}");
    let delim = delim.as_bytes();
    let mut at = find(body, delim, 0).ok_or("a multipart answer without its boundary")?;
    // Only blank lines may come before the first delimiter (nginx sends one CRLF).
    if body[..at].iter().any(|&b| b != b'\r' && b != b'\n') {
        return Err("bytes before the first multipart boundary".into());
    }
    let mut parts = Vec::new();
    loop {
        at += delim.len();
        if body.get(at..at + 2) == Some(b"--") {
            return Ok(parts);
        }
        // Transport padding, then CRLF.
        while matches!(body.get(at), Some(b' ') | Some(b'\t')) {
            at += 1;
        }
        if body.get(at..at + 2) != Some(b"\r\n") {
            return Err("a multipart boundary not followed by a line end".into());
        }
        at += 2;
        let end = find(body, b"\r\n\r\n", at).ok_or("a multipart part without its blank line")?;
        let mut range = None;
        for line in body[at..end].split(|&b| b == b'\n') {
            let line = String::from_utf8_lossy(line);
            let line = line.trim_end_matches('\r');
            if let Some((k, v)) = line.split_once(':') {
                if k.trim().eq_ignore_ascii_case("content-range") {
                    range = parse_content_range(v)?.range;
                }
            }
        }
        let (first, last) = range.ok_or("a multipart part without a Content-Range")?;
        let start = end + 4;
        let n = usize::try_from(last - first + 1).map_err(|_| "a part larger than memory")?;
        let stop = start
            .checked_add(n)
            .filter(|&s| s <= body.len())
            .ok_or("a multipart part longer than the body")?;
        parts.push(Part {
            first,
            last,
            data: start..stop,
        });
        // CRLF, then the next delimiter.
        if body.get(stop..stop + 2) != Some(b"\r\n")
            || body.get(stop + 2..stop + 2 + delim.len()) != Some(delim)
        {
            return Err("a multipart part not followed by its boundary".into());
        }
        at = stop + 2;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn content_ranges_as_servers_send_them() {
        let r = parse_content_range("bytes 0-99/1000").unwrap();
        assert_eq!((r.range, r.total), (Some((0, 99)), Some(1000)));
        let r = parse_content_range("Bytes 5-5/*").unwrap();
        assert_eq!((r.range, r.total), (Some((5, 5)), None));
        let r = parse_content_range("bytes */1234").unwrap();
        assert_eq!((r.range, r.total), (None, Some(1234)));
        for bad in [
            "",
            "bytes",
            "bytes 9-3/100",
            "bytes 0-100/100",
            "bytes -1-3/9",
            "items 0-1/2",
            "bytes 0-1",
            "bytes */*",
            "bytes 0-99999999999999999999999/1",
            "bytes 0-1/18446744073709551616",
            "bytes \u{e9}-1/2",
        ] {
            assert!(parse_content_range(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn multipart_byteranges_as_nginx_sends_it() {
        let ct = "multipart/byteranges; boundary=00000000000000000001";
        let b = byteranges_boundary(ct).unwrap();
        assert_eq!(b, "00000000000000000001");
        assert_eq!(
            byteranges_boundary("multipart/byteranges; boundary=\"a b\""),
            Some("a b")
        );
        assert_eq!(byteranges_boundary("application/zip"), None);
        let body = b"\r\n--00000000000000000001\r\nContent-Type: application/zip\r\nContent-Range: bytes 0-3/100\r\n\r\n--00\r\n--00000000000000000001\r\nContent-Range: bytes 50-51/100\r\n\r\nxy\r\n--00000000000000000001--\r\n";
        let parts = parse_byteranges(body, b).unwrap();
        assert_eq!(parts.len(), 2);
        // The first part's data holds the boundary's start: its length comes from its range.
        assert_eq!(&body[parts[0].data.clone()], b"--00");
        assert_eq!((parts[1].first, parts[1].last), (50, 51));
        assert_eq!(&body[parts[1].data.clone()], b"xy");
        // Cut anywhere, or lying about a length: an error, never a panic.
        // (The closing delimiter's own line end is optional.)
        for cut in 0..body.len() - 2 {
            assert!(parse_byteranges(&body[..cut], b).is_err(), "{cut}");
        }
        let lie = String::from_utf8_lossy(body).replace("bytes 50-51", "bytes 50-99");
        assert!(parse_byteranges(lie.as_bytes(), b).is_err());
    }

    /// A quick deterministic mutation run over the answer above (cargo-fuzz runs the real one:
    /// fuzz/fuzz_targets/http_range.rs): flipped, cut and repeated bytes give parts inside the
    /// body, as long as their ranges, or an error; never a panic.
    #[test]
    fn mutated_answers_are_parts_or_errors() {
        let seed = b"\r\n--B\r\nContent-Range: bytes 0-3/100\r\n\r\n--B!\r\n--B\r\nContent-Range: bytes 50-51/100\r\n\r\nxy\r\n--B--\r\n";
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        for _ in 0..20_000 {
            let mut m = seed.to_vec();
            for _ in 0..1 + next() % 4 {
                if m.is_empty() {
                    break;
                }
                let i = (next() as usize) % m.len();
                match next() % 4 {
                    0 => m[i] = next() as u8,
                    1 => m.truncate(i),
                    2 => m.insert(i, b"0123456789-/,\r\n"[(next() % 15) as usize]),
                    _ => {
                        let tail = m[i..].to_vec();
                        m.extend_from_slice(&tail[..tail.len().min(16)]);
                    }
                }
            }
            if let Ok(parts) = parse_byteranges(&m, "B") {
                for p in parts {
                    assert!(p.data.end <= m.len());
                    assert_eq!(p.data.len() as u64, p.last - p.first + 1);
                }
            }
            let text = String::from_utf8_lossy(&m[..m.len().min(40)]).into_owned();
            if let Ok(r) = parse_content_range(text.trim_start_matches(['\r', '\n', '-'])) {
                if let Some((a, b)) = r.range {
                    assert!(a <= b && r.total.is_none_or(|t| b < t));
                }
            }
        }
    }
}
