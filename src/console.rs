//! What the user is told on the terminal, below every layer: `note!` prints a line to stderr for
//! any module (the signal handler's last word included). Commands print their results to stdout
//! with `cli`'s `say!`.

use std::io::Write;

/// A line for the user on stderr (what `eprintln!` would print). A closed or failing stderr is
/// no reason to fail a run, nor to panic in the middle of a commit as `eprintln!` does: the line
/// is dropped.
#[macro_export]
macro_rules! note {
    ($($t:tt)*) => { $crate::console::note_line(format_args!($($t)*)) };
}

pub fn note_line(args: std::fmt::Arguments) {
    let _ = writeln!(std::io::stderr().lock(), "{args}");
}
