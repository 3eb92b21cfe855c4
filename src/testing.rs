//! Test helpers shared by unit and integration tests, with std only: a dev-dependency such as
//! `tempfile` would unify features into shared crates and make `cargo test --release` rebuild
//! what the README's `cargo build --release` built (Cargo.toml says more).
#![doc(hidden)]

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// A fresh folder under the system temp dir, removed with its contents on drop.
pub struct TempDir(PathBuf);

impl TempDir {
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

pub fn tempdir() -> std::io::Result<TempDir> {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    let n = NEXT.fetch_add(1, Ordering::SeqCst);
    let p = std::env::temp_dir().join(format!("calvin-test-{}-{n}-{nanos}", std::process::id()));
    std::fs::create_dir(&p)?;
    Ok(TempDir(p))
}
