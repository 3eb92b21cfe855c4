//! Progress bars on long work, silent when stderr is not a terminal (CI, pipes) or `--quiet`.

use std::io::IsTerminal;

use indicatif::{ProgressBar, ProgressState, ProgressStyle};

/// Whole frames per second, grouped by thousands: indicatif's own `{per_sec}` prints
/// `8,272.6313/s`.
pub fn rate(per_sec: f64) -> String {
    let n = per_sec.max(0.0).round() as u64;
    let digits = n.to_string();
    let mut out = String::new();
    for (i, c) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    format!("{out} frames/s")
}

pub fn bar(len: u64, what: &str, quiet: bool) -> ProgressBar {
    if quiet || !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{msg:>10} [{bar:30}] {pos}/{len} frames  {rate}  ETA {eta}")
            .expect("static template")
            .with_key("rate", |s: &ProgressState, w: &mut dyn std::fmt::Write| {
                let _ = w.write_str(&rate(s.per_sec()));
            })
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

/// Bytes read, with bytes/s: `len` 0 for a stream of unknown length (a spinner).
pub fn bytes_bar_of(len: u64, what: &str, quiet: bool) -> ProgressBar {
    if quiet || !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let (pb, t) = if len == 0 {
        (
            ProgressBar::new_spinner(),
            "{spinner} {msg} {bytes}  {bytes_per_sec}  {elapsed}",
        )
    } else {
        (
            ProgressBar::new(len),
            "{msg:>10} [{bar:30}] {bytes}/{total_bytes}  {bytes_per_sec}  ETA {eta}",
        )
    };
    pb.set_style(
        ProgressStyle::with_template(t)
            .expect("static template")
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

/// A stream's bytes (length unknown).
pub fn bytes_bar(what: &str, quiet: bool) -> ProgressBar {
    bytes_bar_of(0, what, quiet)
}

#[cfg(test)]
mod tests {
    #[test]
    fn rates_are_whole_frames_per_second() {
        assert_eq!(super::rate(8272.6313), "8,273 frames/s");
        assert_eq!(super::rate(108_000.4), "108,000 frames/s");
        assert_eq!(super::rate(0.4), "0 frames/s");
        assert_eq!(super::rate(999.5), "1,000 frames/s");
    }
}
