//! `calvin-tool verify ARCHIVE... [--sha256sum FILE]`
//!
//! Checks a download before days go into it: the SHA-256 of each archive against the
//! maintainers' `sha256sum.txt` (by default the one beside the archive), and its structure: the
//! central directory, and every member's data read back against its CRC-32. Prints one verdict
//! per archive; exits 0 only when every archive passes both, 1 when one fails, 2 on an error.
//! A progress bar shows bytes and bytes/s.

use std::path::PathBuf;
use std::process::ExitCode;

use crate::error::{Error, Result};
use crate::source::zip::verify;

/// Check CALVIN zip archives: SHA-256 against sha256sum.txt, and every member's CRC-32
#[derive(clap::Args)]
pub struct Args {
    /// Zip archives as downloaded (task_D_D.zip, ...)
    #[arg(required = true)]
    pub archives: Vec<PathBuf>,
    /// The checksum list (`SHA256  FILE` lines); default: sha256sum.txt beside each archive
    #[arg(long, value_name = "FILE")]
    pub sha256sum: Option<PathBuf>,
    /// No progress bar
    #[arg(long, short)]
    pub quiet: bool,
}

pub fn run(a: Args) -> Result<ExitCode> {
    let mut ok = true;
    for path in &a.archives {
        let list = match &a.sha256sum {
            Some(p) => Some(p.clone()),
            None => path
                .parent()
                .map(|d| d.join("sha256sum.txt"))
                .filter(|p| p.is_file()),
        };
        let sums = list.as_ref().map(|p| verify::read_sums(p)).transpose()?;
        let name = path
            .file_name()
            .map_or(String::new(), |n| n.to_string_lossy().into_owned());
        let len = std::fs::metadata(path)
            .map_err(|e| Error::new(path, e.to_string()))?
            .len();
        if len > 0 && !crate::source::zip::is_zip(path) {
            ok = false;
            say!(
                "{}: NOT A ZIP ARCHIVE: it does not start with a zip header (nothing to verify)",
                path.display()
            )?;
            continue;
        }
        let bar = crate::progress::bytes_bar_of(2 * len, &name, a.quiet);
        let v = verify::verify(path, &bar)?;
        bar.finish_and_clear();
        let shown = path.display();
        match (&sums, &list) {
            (Some(sums), Some(list)) => match sums.iter().find(|(f, _)| *f == name) {
                Some((_, want)) if *want == v.sha256 => say!(
                    "{shown}: SHA-256 OK ({}, as {} lists)",
                    v.sha256,
                    list.display()
                )?,
                Some((_, want)) => {
                    ok = false;
                    say!(
                        "{shown}: SHA-256 MISMATCH: the file has {}, {} lists {want}",
                        v.sha256,
                        list.display()
                    )?;
                }
                None => {
                    ok = false;
                    say!(
                        "{shown}: SHA-256 {} (not checked: {} does not list {name})",
                        v.sha256,
                        list.display()
                    )?;
                }
            },
            _ => {
                ok = false;
                say!(
                    "{shown}: SHA-256 {} (not checked: no sha256sum.txt beside it; pass --sha256sum FILE)",
                    v.sha256
                )?;
            }
        }
        if let Some(t) = &v.truncated {
            ok = false;
            say!("{shown}: TRUNCATED: {t}")?;
        }
        for (member, why) in &v.bad {
            ok = false;
            say!("{shown}: member {member}: {why}")?;
        }
        if v.truncated.is_none() && v.bad.is_empty() {
            say!(
                "{shown}: structure OK: central directory and the CRC-32 of all {} members ({} bytes)",
                v.members, v.bytes
            )?;
        }
    }
    Ok(if ok {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}
