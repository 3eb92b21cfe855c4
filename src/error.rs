//! One error type: every message names the file (and member) it is about, so a user with
//! 2.4 M frames can find the broken one.

use std::fmt;
use std::path::{Path, PathBuf};

#[derive(Debug)]
pub struct Error {
    pub path: Option<PathBuf>,
    pub detail: String,
    /// The detail already says what to do next (`main` adds no way forward of its own).
    pub advised: bool,
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn new(path: impl AsRef<Path>, detail: impl Into<String>) -> Self {
        Error {
            path: Some(path.as_ref().to_path_buf()),
            detail: detail.into(),
            advised: false,
        }
    }
    pub fn msg(detail: impl Into<String>) -> Self {
        Error {
            path: None,
            detail: detail.into(),
            advised: false,
        }
    }
    /// Attach a path to an error that has none yet (inner readers work on bytes).
    pub fn in_file(mut self, path: impl AsRef<Path>) -> Self {
        if self.path.is_none() {
            self.path = Some(path.as_ref().to_path_buf());
        }
        self
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.path {
            Some(p) => write!(f, "{}: {}", p.display(), self.detail),
            None => write!(f, "{}", self.detail),
        }
    }
}

impl std::error::Error for Error {}

/// `io::Error` with the file it happened on.
pub trait IoContext<T> {
    fn at(self, path: &Path) -> Result<T>;
}

impl<T, E: fmt::Display> IoContext<T> for std::result::Result<T, E> {
    fn at(self, path: &Path) -> Result<T> {
        self.map_err(|e| Error::new(path, e.to_string()))
    }
}

/// An error with its causes: `mcap` and `parquet` wrap the `io::Error` that says what really
/// happened ("No space left on device") behind a generic message.
pub fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        let t = c.to_string();
        if !s.contains(&t) {
            s = format!("{s}: {t}");
        }
        cur = c.source();
    }
    s
}

/// Run `f`, turning a panic into an error about `path` (a worker thread's panic must end the
/// run with a message, not abort it or leave the others waiting).
pub fn catch<T>(path: &Path, f: impl FnOnce() -> Result<T>) -> Result<T> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(p) => Err(Error::new(
            path,
            format!(
                "internal error: {} (a bug; please report it)",
                panic_text(&p)
            ),
        )),
    }
}

pub fn panic_text(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "panic".into())
}
