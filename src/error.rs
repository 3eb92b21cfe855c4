//! One error type: every message names the file (and member) it is about, so a user with
//! 2.4 M frames can find the broken one.

use std::fmt;
use std::path::{Path, PathBuf};

#[derive(Debug)]
pub struct Error {
    pub path: Option<PathBuf>,
    pub detail: String,
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn new(path: impl AsRef<Path>, detail: impl Into<String>) -> Self {
        Error {
            path: Some(path.as_ref().to_path_buf()),
            detail: detail.into(),
        }
    }
    pub fn msg(detail: impl Into<String>) -> Self {
        Error {
            path: None,
            detail: detail.into(),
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
