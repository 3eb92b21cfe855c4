//! `report`'s output: one self-contained HTML page ([`page`]) with plotters' SVG charts
//! ([`charts`]), written atomically ([`write_atomic`]). Dependencies run one way:
//! page -> charts -> html. `info`'s text is worded here too ([`text`]).
pub mod charts;
pub mod html;
pub mod page;
pub mod text;

use std::io::Write;
use std::path::Path;

use crate::error::{Error, IoContext, Result};
use crate::sink::output::{fsync_on, sync_dir};

/// Whether a report may be written to `path`: an `.html` file name (never a dataset's own file),
/// not a folder, and no earlier report unless `force`. Checked before the run and again at the end.
pub fn check_target(path: &Path, force: bool) -> Result<()> {
    if path.is_dir() {
        return Err(Error::new(
            path,
            "is a folder: give the report's file name, e.g. OUT/report.html",
        ));
    }
    // The name first: `--out .../episode_0000001.npz` is not "an earlier report".
    if !path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("html") || e.eq_ignore_ascii_case("htm"))
    {
        return Err(Error::new(
            path,
            "is not an .html file name: the report is one HTML page (e.g. OUT/report.html)",
        ));
    }
    if !force && std::fs::symlink_metadata(path).is_ok() {
        return Err(Error::new(
            path,
            "exists (an earlier report): --force replaces it",
        ));
    }
    Ok(())
}

/// Write `text` to `path` so that readers see the old file or the whole new one, never a part:
/// a temporary file beside it (created exclusively under a random name), fsynced,
/// renamed over `path`, and the folder fsynced. Without `force` an existing file is refused.
pub fn write_atomic(path: &Path, text: &str, force: bool) -> Result<()> {
    check_target(path, force)?;
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir).at(&dir)?;
    // Exclusive, no symlink followed, a random name: nothing planted beside the page is written.
    let tmp = crate::fsx::temp_name(path);
    let mut f = crate::fsx::create_new(&tmp)?;
    let written = (|| -> std::io::Result<()> {
        f.write_all(text.as_bytes())?;
        if fsync_on() {
            f.sync_all()?;
        }
        Ok(())
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::new(&tmp, e.to_string()));
    }
    crate::cancel::check().inspect_err(|_| {
        let _ = std::fs::remove_file(&tmp);
    })?;
    if let Err(e) = std::fs::rename(&tmp, path) {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::new(path, e.to_string()));
    }
    if fsync_on() {
        sync_dir(&dir)?;
    }
    Ok(())
}
