//! What we parse of a server's answer to a range request ourselves: `Content-Range`
//! (RFC 9110 §14.4). The client crate parses the rest of HTTP. Fuzzed (fuzz/fuzz_targets/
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
}
