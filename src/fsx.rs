//! File-system calls with the tool's safety rules, in one place (docs/reliability.md, threat model):
//!
//! - inputs are opened non-blocking and must be regular files: a FIFO, socket or device named as a
//!   frame or side file is an error naming it, never an `open(2)` that blocks forever;
//! - files we create are created exclusively (`O_CREAT | O_EXCL | O_NOFOLLOW`), under names with
//!   a random part where they sit beside a user's files: a planted symlink is an error, never
//!   followed;
//! - once a forced stop has begun (a second signal, [`crate::cancel`]), no new file or folder is
//!   created: writers that still run get an error, so the staging folder, once removed, stays
//!   removed.

use std::fs::{File, OpenOptions};
use std::io::Read;
use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
use std::path::{Path, PathBuf};
use std::sync::RwLock;

use crate::error::{Error, Result};

/// true once a forced stop removes the staging folders: creating is refused from then on.
static STOPPING: RwLock<bool> = RwLock::new(false);

/// Refuse every later create, waiting for those under way (called by the signal handler).
pub(crate) fn stop_creating() {
    *STOPPING.write().unwrap_or_else(|e| e.into_inner()) = true;
}

fn gate<T>(path: &Path, f: impl FnOnce() -> std::io::Result<T>) -> Result<T> {
    let g = STOPPING.read().unwrap_or_else(|e| e.into_inner());
    if *g {
        return Err(Error::new(path, "not created: the run is being stopped"));
    }
    f().map_err(|e| Error::new(path, e.to_string()))
}

fn kind(ft: std::fs::FileType) -> &'static str {
    if ft.is_fifo() {
        "a FIFO (named pipe)"
    } else if ft.is_socket() {
        "a socket"
    } else if ft.is_block_device() || ft.is_char_device() {
        "a device"
    } else if ft.is_dir() {
        "a folder"
    } else {
        "not a regular file"
    }
}

/// The lock file a writing command holds in OUT (`sink::output`), which the signal handler
/// (`cancel`) also knows: here, below both, so neither imports the other for it.
pub const LOCK: &str = ".calvin-tool.lock";

/// What `path` is when it is neither a regular file nor a folder (a FIFO, a socket, a
/// device), following links; `None` for those two and for a path that does not exist.
pub fn special_kind(path: &Path) -> Option<&'static str> {
    let ft = std::fs::metadata(path).ok()?.file_type();
    (!ft.is_file() && !ft.is_dir()).then(|| kind(ft))
}

/// Open an input file for reading. Non-blocking (a FIFO does not wait for a writer), then the
/// opened file itself must be regular; a missing file keeps its `NotFound` kind for the caller.
pub fn open_input(path: &Path) -> std::io::Result<File> {
    Ok(open_input_sized(path)?.0)
}

/// [`open_input`] and the file's length, from the one `fstat` that checks its type (a frame
/// file is opened 20,000 times a benchmark run: a second `fstat` each was 5% of the syscalls).
pub fn open_input_sized(path: &Path) -> std::io::Result<(File, u64)> {
    let f = OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK | libc::O_CLOEXEC)
        .open(path)?;
    let meta = f.metadata()?;
    let ft = meta.file_type();
    if !ft.is_file() {
        return Err(std::io::Error::other(format!(
            "is {}, not a regular file",
            kind(ft)
        )));
    }
    Ok((f, meta.len()))
}

/// A whole input file (side files, YAML, JSON), through [`open_input`].
pub fn read_input(path: &Path) -> std::io::Result<Vec<u8>> {
    let (mut f, len) = open_input_sized(path)?;
    let mut v = Vec::with_capacity(len as usize + 1);
    f.read_to_end(&mut v)?;
    Ok(v)
}

/// [`read_input`] as UTF-8 text.
pub fn read_input_text(path: &Path) -> std::io::Result<String> {
    String::from_utf8(read_input(path)?)
        .map_err(|_| std::io::Error::new(std::io::ErrorKind::InvalidData, "not UTF-8 text"))
}

/// Create a new file for writing: never an existing file, never through a symlink.
pub fn create_new(path: &Path) -> Result<File> {
    gate(path, || {
        OpenOptions::new()
            .write(true)
            .create_new(true)
            .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC)
            .open(path)
    })
}

/// Write a new file whole ([`create_new`]).
pub fn write_new(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let mut f = create_new(path)?;
    f.write_all(bytes)
        .map_err(|e| Error::new(path, e.to_string()))
}

/// `create_dir_all` under the same gate.
pub fn create_dir_all(path: &Path) -> Result<()> {
    gate(path, || std::fs::create_dir_all(path))
}

/// Create a folder (`all`: with its parents) and, in the same gated step, tell the signal
/// handler about it (`register`): a forced stop waits for creates under way before it reads
/// what to remove, so it either sees the folder registered or the folder is never created.
pub fn create_dir_registered(path: &Path, all: bool, register: impl FnOnce()) -> Result<()> {
    gate(path, || {
        if all {
            std::fs::create_dir_all(path)?;
        } else {
            std::fs::create_dir(path)?;
        }
        register();
        Ok(())
    })
}

/// 16 hex digits from the kernel's random source: names nobody can plant a file at in advance.
pub fn random_hex() -> String {
    let mut b = [0u8; 8];
    // SAFETY: getrandom writes at most `b.len()` bytes into `b`.
    let n = unsafe { libc::getrandom(b.as_mut_ptr().cast(), b.len(), 0) };
    if n != b.len() as isize {
        // No getrandom (very old kernels): time and pid, still unique per run.
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        b = (t ^ ((std::process::id() as u64) << 40)).to_le_bytes();
    }
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// `dir/.name.<random>.tmp`: hidden (pyarrow, polars and duckdb skip dot-files), unpredictable,
/// renamed to `final_path` when complete.
pub fn temp_name(final_path: &Path) -> PathBuf {
    let name = final_path
        .file_name()
        .map_or_else(|| "out".into(), |n| n.to_string_lossy().into_owned());
    final_path.with_file_name(format!(".{name}.{}.tmp", random_hex()))
}

/// A name read from an input (a split, a language folder) that becomes a folder of OUT: one
/// plain path component, visible, printable. Anything else (`..`, `/abs`, `a/b`, a control
/// character) is refused, so no input can make us write outside OUT.
pub fn check_name(what: &str, name: &str) -> std::result::Result<(), String> {
    let ok = !name.is_empty()
        && name.len() <= 128
        && !name.starts_with('.')
        && !name
            .chars()
            .any(|c| c == '/' || c == '\\' || c.is_control());
    if ok {
        Ok(())
    } else {
        Err(format!(
            "{what} name {name:?} is not a plain folder name (it would become a path of OUT; \
             allowed: up to 128 characters, no '/', '\\', control characters or leading '.')"
        ))
    }
}

/// `rel` inside `base` is a regular file reached through real folders only: no component is a
/// symlink, none is a FIFO, socket or device. What a merge takes from a shard must be the bytes
/// it hashed, inside the shard: a link would put a symlink into OUT (a hard link of the link
/// itself), or resolve to another file from OUT than where it was hashed. `base` itself (the
/// shard folder the user named) may be a link.
pub fn regular_file_in(base: &Path, rel: &Path) -> Result<std::fs::Metadata> {
    let mut p = base.to_path_buf();
    let parts: Vec<_> = rel.components().collect();
    for (i, c) in parts.iter().enumerate() {
        p.push(c);
        let md = std::fs::symlink_metadata(&p).map_err(|e| Error::new(&p, e.to_string()))?;
        let last = i + 1 == parts.len();
        let ft = md.file_type();
        if ft.is_symlink() {
            return Err(Error::new(
                &p,
                "is a symlink: a shard holds its own files only (a link would put a symlink, or another file, into OUT)",
            ));
        }
        if last && !ft.is_file() {
            return Err(Error::new(
                &p,
                format!("is {}, not a regular file", kind(ft)),
            ));
        }
        if !last && !ft.is_dir() {
            return Err(Error::new(&p, format!("is {}, not a folder", kind(ft))));
        }
        if last {
            return Ok(md);
        }
    }
    Err(Error::new(base, "an empty path is no file"))
}

/// Link `src` to `dst` (a new name for the same bytes: a shard keeps its file), or copy where a
/// link cannot be made (another file system); `dst`'s folder is made. `src` must be a regular
/// file, never a symlink: `hard_link` links a symlink itself, which would put it into OUT.
pub fn link_or_copy(src: &Path, dst: &Path) -> Result<()> {
    let md = std::fs::symlink_metadata(src).map_err(|e| Error::new(src, e.to_string()))?;
    if !md.file_type().is_file() {
        return Err(Error::new(
            src,
            format!(
                "is {}, not a regular file: refusing to put it into the output",
                if md.file_type().is_symlink() {
                    "a symlink"
                } else {
                    kind(md.file_type())
                }
            ),
        ));
    }
    if let Some(d) = dst.parent() {
        create_dir_all(d)?;
    }
    if std::fs::hard_link(src, dst).is_ok() {
        return Ok(());
    }
    std::fs::copy(src, dst)
        .map(|_| ())
        .map_err(|e| Error::new(dst, e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fifo_is_refused_without_blocking() {
        let t = crate::testing::tempdir().unwrap();
        let p = t.path().join("episode_0000000.npz");
        let c = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let e = open_input(&p).unwrap_err().to_string();
        assert!(e.contains("FIFO"), "{e}");
        let link = t.path().join("link.npz");
        std::os::unix::fs::symlink(&p, &link).unwrap();
        assert!(open_input(&link).unwrap_err().to_string().contains("FIFO"));
    }

    #[test]
    fn create_new_never_follows_a_planted_symlink() {
        let t = crate::testing::tempdir().unwrap();
        let target = t.path().join("precious");
        std::fs::write(&target, "keep").unwrap();
        let p = t.path().join(".x.tmp");
        std::os::unix::fs::symlink(&target, &p).unwrap();
        assert!(create_new(&p).is_err());
        assert_eq!(std::fs::read_to_string(&target).unwrap(), "keep");
        assert_ne!(temp_name(&target), temp_name(&target));
    }

    #[test]
    fn names_that_would_leave_out_are_refused() {
        for bad in [
            "", ".", "..", "../x", "/abs", "a/b", "a\\b", ".hidden", "a\nb",
        ] {
            assert!(check_name("split", bad).is_err(), "{bad:?}");
        }
        for good in [
            "training",
            "validation",
            "lang_paraphrase-MiniLM-L3-v2",
            "x y",
        ] {
            assert!(check_name("split", good).is_ok(), "{good:?}");
        }
    }
}
