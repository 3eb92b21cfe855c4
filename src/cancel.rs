//! SIGINT and SIGTERM: the run stops at its next frame, its staging folder is removed and the
//! process exits 130 / 143, leaving OUT as it was.
//!
//! The handler only raises a flag; readers and writers poll it ([`check`]) and unwind through
//! their normal error path, so every `Output` drops and cleans its own staging folder. If the
//! run has not ended within [`GRACE`] (a write blocked on a dead NFS server, say), or a second
//! signal arrives, the handler stops it by force: no new file can be created from then on
//! ([`crate::fsx`]), child processes (ffmpeg) are killed, the staging folders are removed, an OUT
//! the run created is removed again, and the process exits.
//! A commit in progress (a few renames) is let finish: it is what makes the new output whole;
//! the exit message then says that OUT holds the new output.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicI32, Ordering::SeqCst};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use crate::error::{Error, Result};

static SIGNAL: AtomicI32 = AtomicI32::new(0);
static STATE: Mutex<State> = Mutex::new(State {
    committing: false,
    committed: false,
    forced: false,
    exiting: false,
    staging: Vec::new(),
    created_outs: Vec::new(),
    children: Vec::new(),
});

struct State {
    committing: bool,
    /// An output of this run was committed: OUT holds the new output.
    committed: bool,
    /// The handler has begun a forced stop: no commit may begin.
    forced: bool,
    /// The run has returned and cleaned up (its `Output`s dropped): the process is exiting on
    /// its own, and a forced stop has nothing left to do.
    exiting: bool,
    /// (staging folder, OUT when the run created it)
    staging: Vec<(PathBuf, Option<PathBuf>)>,
    /// OUT folders this run created, from the moment they exist (before their staging does).
    created_outs: Vec<PathBuf>,
    /// Process groups of child processes (ffmpeg) to kill on a forced stop.
    children: Vec<i32>,
}

fn state() -> std::sync::MutexGuard<'static, State> {
    STATE.lock().unwrap_or_else(|e| e.into_inner())
}

const GRACE: Duration = Duration::from_secs(5);

/// Start the signal thread (once, from `main`).
pub fn install() {
    use signal_hook::consts::{SIGINT, SIGTERM};
    let Ok(mut signals) = signal_hook::iterator::Signals::new([SIGINT, SIGTERM]) else {
        return;
    };
    std::thread::spawn(move || {
        let Some(sig) = signals.forever().next() else {
            return;
        };
        SIGNAL.store(sig, SeqCst);
        let t0 = Instant::now();
        let mut again = false;
        loop {
            std::thread::sleep(Duration::from_millis(20));
            again |= signals.pending().next().is_some();
            let mut st = state();
            if st.committing {
                continue;
            }
            if again || t0.elapsed() > GRACE {
                if st.exiting {
                    return;
                }
                // Under the lock: a commit that has not begun never will.
                st.forced = true;
                break;
            }
        }
        crate::fsx::stop_creating();
        // After stop_creating: every folder created so far is registered (fsx's gate).
        let (dirs, outs, children) = {
            let st = state();
            (
                st.staging.clone(),
                st.created_outs.clone(),
                st.children.clone(),
            )
        };
        for pgid in children {
            // SAFETY: kill(2) of a process group we started.
            unsafe {
                libc::kill(-pgid, libc::SIGKILL);
            }
        }
        for (d, created) in dirs {
            // Moved aside first: the run's threads name it by path, so from here on nothing is
            // created or renamed into it, and a removal the run has begun (an `Output` being
            // dropped) cannot race this one.
            let aside = d.with_file_name(format!(
                "{}.stopped",
                d.file_name().unwrap_or_default().to_string_lossy()
            ));
            let d = if std::fs::rename(&d, &aside).is_ok() {
                aside
            } else {
                d
            };
            for _ in 0..5 {
                if std::fs::remove_dir_all(&d).is_ok() || !d.exists() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            if let Some(out) = created {
                remove_if_only_lock(&out);
            }
        }
        for out in outs {
            remove_if_only_lock(&out);
        }
        // Said apart from a run that stopped itself, so that a test (or a user) can tell.
        let why = if again {
            "a second signal"
        } else {
            "the run did not stop within 5 s"
        };
        crate::note!("error: {} (stopped by force: {why})", outcome(sig));
        std::process::exit(128 + sig);
    });
}

/// The run has returned (called by `main` before it prints and exits). If a forced stop is under
/// way, this thread waits for it: the handler removes what is left and exits the process itself,
/// and an exit from here would cut its removal short. Otherwise a later forced stop stands down.
pub fn exiting() {
    let mut st = state();
    if st.forced {
        drop(st);
        loop {
            std::thread::park();
        }
    }
    st.exiting = true;
}

/// What an interrupted run did to OUT, for its last line.
pub fn outcome(sig: i32) -> String {
    if state().committed {
        format!(
            "interrupted by {} after the output was committed: OUT holds the new, complete output",
            name(sig)
        )
    } else {
        format!(
            "interrupted by {}; staging removed, OUT left as it was",
            name(sig)
        )
    }
}

/// The signal that interrupted the run, if any.
pub fn signal() -> Option<i32> {
    match SIGNAL.load(SeqCst) {
        0 => None,
        s => Some(s),
    }
}

pub fn name(sig: i32) -> &'static str {
    match sig {
        2 => "SIGINT",
        15 => "SIGTERM",
        _ => "a signal",
    }
}

/// An error once a signal has arrived: polled between frames.
pub fn check() -> Result<()> {
    match signal() {
        None => Ok(()),
        Some(s) => Err(Error::msg(format!("interrupted by {}", name(s)))),
    }
}

/// An OUT folder this run has just created: a forced stop removes it again while it holds
/// nothing but the lock.
pub(crate) fn register_created_out(out: &Path) {
    state().created_outs.push(out.to_path_buf());
}

pub(crate) fn register(staging: PathBuf, created_out: Option<PathBuf>) {
    state().staging.push((staging, created_out));
}

pub(crate) fn unregister(staging: &Path) {
    state().staging.retain(|(p, _)| p != staging);
}

/// A child process in its own process group (its pid), killed on a forced stop.
pub(crate) fn register_child(pid: u32) {
    state().children.push(pid as i32);
}

pub(crate) fn unregister_child(pid: u32) {
    state().children.retain(|&p| p != pid as i32);
}

/// Enter the commit: refused once a signal has arrived (checked and set under one lock, so the
/// handler either waits for the whole commit or the commit never starts).
pub(crate) fn begin_commit() -> Result<()> {
    let mut st = state();
    if st.forced || signal().is_some() {
        drop(st);
        check()?;
        return Err(Error::msg("interrupted"));
    }
    st.committing = true;
    Ok(())
}

pub(crate) fn end_commit(committed: bool) {
    let mut st = state();
    st.committing = false;
    st.committed |= committed;
}

/// An OUT this run created and that holds nothing but the lock file is removed (unlinking the
/// lock while holding it: a waiting run sees the inode change and locks anew).
pub(crate) fn remove_if_only_lock(out: &Path) {
    let only_lock = std::fs::read_dir(out)
        .map(|rd| rd.flatten().all(|e| e.file_name() == crate::fsx::LOCK))
        .unwrap_or(false);
    if only_lock {
        let _ = std::fs::remove_file(out.join(crate::fsx::LOCK));
        let _ = std::fs::remove_dir(out);
    }
}
