//! Durability: files fsynced in the background as they are finished, folders at the commit.

use std::collections::BTreeSet;
use std::fs::File;
use std::path::{Path, PathBuf};

use crate::error::{Error, IoContext, Result};

/// fsyncs finished files in the background while the run goes on, so that the commit has little
/// left to wait for (an MCAP conversion is mostly data the disk has to write anyway).
pub(super) struct Syncer {
    tx: Option<std::sync::mpsc::Sender<PathBuf>>,
    done: Option<std::thread::JoinHandle<Result<BTreeSet<PathBuf>>>>,
}

impl Syncer {
    /// Have `path` fsynced soon, in the background.
    pub(super) fn send(&self, path: &Path) {
        if let Some(tx) = &self.tx {
            let _ = tx.send(path.to_path_buf());
        }
    }

    pub(super) fn start() -> Syncer {
        let (tx, rx) = std::sync::mpsc::channel::<PathBuf>();
        let done = std::thread::spawn(move || {
            let mut synced = BTreeSet::new();
            for p in rx {
                File::open(&p).and_then(|h| h.sync_all()).at(&p)?;
                synced.insert(p);
            }
            Ok(synced)
        });
        Syncer {
            tx: Some(tx),
            done: Some(done),
        }
    }

    /// Stop and return the files already synced.
    pub(super) fn finish(&mut self) -> Result<BTreeSet<PathBuf>> {
        self.tx.take();
        match self.done.take().map(|h| h.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(Error::msg("internal error: the fsync thread panicked")),
            None => Ok(BTreeSet::new()),
        }
    }
}

pub(crate) fn fsync_on() -> bool {
    std::env::var("CALVIN_TOOL_FSYNC").map_or(true, |v| v != "0")
}

pub(crate) fn sync_dir(d: &Path) -> Result<()> {
    File::open(d).and_then(|f| f.sync_all()).at(d)
}
