//! Helpers for integration tests: run the built binary in a temp workdir.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn fixture(name: &str) -> PathBuf {
    repo().join("fixtures").join(name)
}

pub fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_calvin-tool"))
}

pub struct Run {
    pub code: i32,
    pub stdout: String,
    pub stderr: String,
}

fn done(o: Output) -> Run {
    Run {
        code: o.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&o.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&o.stderr).into_owned(),
    }
}

pub fn run(args: &[&str], cwd: &Path) -> Run {
    done(
        Command::new(bin())
            .args(args)
            .current_dir(cwd)
            .output()
            .expect("run calvin-tool"),
    )
}

/// Run with the address space capped (bytes), so a test fails if the tool allocates what a
/// lying header claims.
pub fn run_capped(args: &[&str], cwd: &Path, limit_kib: u64) -> Run {
    let mut cmd = Command::new("sh");
    cmd.arg("-c")
        .arg(format!("ulimit -v {limit_kib} && exec \"$0\" \"$@\""))
        .arg(bin())
        .args(args)
        .current_dir(cwd);
    done(cmd.output().expect("run calvin-tool"))
}

/// Every regular file below `dir`, relative, sorted; OUT's lock file (`.calvin-tool.lock`, left
/// in place on purpose: see src/sink/output.rs) is not an output and is left out.
pub fn files(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    fn walk(d: &Path, base: &Path, out: &mut Vec<String>) {
        if let Ok(rd) = std::fs::read_dir(d) {
            for e in rd.flatten() {
                let p = e.path();
                if p.is_dir() {
                    walk(&p, base, out);
                } else if e.file_name() != ".calvin-tool.lock" {
                    out.push(p.strip_prefix(base).unwrap().display().to_string());
                }
            }
        }
    }
    walk(dir, dir, &mut out);
    out.sort();
    out
}
