//! Test hooks (docs/reliability.md), inert unless `CALVIN_TOOL_FAULT` is set.

use std::path::Path;

use crate::cancel;

/// Test hook (docs/reliability.md): `CALVIN_TOOL_FAULT=commit:N` SIGKILLs the process at the
/// N-th step of a commit (1: intent record written, then after each file moved or removed), so
/// that tests can kill inside every point of the commit window, not only by timing.
pub(super) fn fault_point(step: &mut u32) {
    *step += 1;
    if let Ok(v) = std::env::var("CALVIN_TOOL_FAULT") {
        if v.strip_prefix("commit:").and_then(|n| n.parse().ok()) == Some(*step) {
            // SAFETY: kill(2) on our own pid.
            unsafe {
                libc::kill(libc::getpid(), libc::SIGKILL);
            }
        }
    }
}

/// Test hook: `CALVIN_TOOL_FAULT=wait:FILE` holds a run, its output staged and OUT locked, until
/// FILE exists (or a signal arrives), so that tests act on a run known to be live and holding
/// the lock instead of guessing with sleeps. Inert unless the variable is set.
pub(super) fn wait_point() {
    let Ok(v) = std::env::var("CALVIN_TOOL_FAULT") else {
        return;
    };
    let Some(flag) = v.strip_prefix("wait:") else {
        return;
    };
    while !Path::new(flag).exists() && cancel::check().is_ok() {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}
