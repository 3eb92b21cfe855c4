//! SIGINT and SIGTERM: the run stops at its next frame, its staging folder is removed and the
//! process exits 130 / 143, leaving OUT as it was.
//!
//! The handler only raises a flag; readers and writers poll it ([`check`]) and unwind through
//! their normal error path, so every `Output` drops and cleans its own staging folder. If the
//! run has not ended within [`GRACE`] (a write blocked on a dead NFS server, say), or a second
//! signal arrives, the handler removes the registered staging folders itself and exits.
//! A commit in progress (a few renames) is let finish: it is what makes the new output whole.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicI32, Ordering::SeqCst};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use crate::error::{Error, Result};

static SIGNAL: AtomicI32 = AtomicI32::new(0);
static COMMITTING: AtomicBool = AtomicBool::new(false);
static STAGING: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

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
        loop {
            std::thread::sleep(Duration::from_millis(20));
            let again = signals.pending().next().is_some();
            if COMMITTING.load(SeqCst) {
                continue;
            }
            if again || t0.elapsed() > GRACE {
                break;
            }
        }
        remove_staging();
        eprintln!(
            "error: interrupted by {}; staging removed, OUT left as it was",
            name(sig)
        );
        std::process::exit(128 + sig);
    });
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

pub(crate) fn register(staging: PathBuf) {
    STAGING
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .push(staging);
}

pub(crate) fn unregister(staging: &std::path::Path) {
    STAGING
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .retain(|p| p != staging);
}

pub(crate) fn set_committing(on: bool) {
    COMMITTING.store(on, SeqCst);
}

fn remove_staging() {
    let dirs = STAGING.lock().unwrap_or_else(|e| e.into_inner()).clone();
    for d in dirs {
        // Writers may still add a file while this runs: retry a few times.
        for _ in 0..5 {
            if std::fs::remove_dir_all(&d).is_ok() || !d.exists() {
                break;
            }
        }
    }
}
