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

/// fsync many files at the commit: first their writeback started all at once
/// (`sync_file_range(SYNC_FILE_RANGE_WRITE)`, Linux; a refusal leaves it to the fsync), then
/// the fsyncs on [`SYNC_THREADS`] threads, so that the disk gets its writes in large batches and
/// concurrent fsyncs share the journal's commits. One fsync at a time per core made a
/// `--to calvin` run (a file per frame) 7x slower with fsync than without; 5,000 frames
/// (1.2 GB in 5,006 files): 3.3-4.0 s before, 2.4 s after, near the disk's ~2.2 s for it.
pub(super) fn sync_files(paths: &[PathBuf]) -> Result<()> {
    #[cfg(target_os = "linux")]
    {
        use std::os::fd::AsRawFd;
        for p in paths {
            if let Ok(f) = File::open(p) {
                // SAFETY: a plain syscall on our own open descriptor; no memory is passed.
                // Its errors are the fsync's to report.
                unsafe { libc::sync_file_range(f.as_raw_fd(), 0, 0, libc::SYNC_FILE_RANGE_WRITE) };
            }
        }
    }
    let next = std::sync::atomic::AtomicUsize::new(0);
    std::thread::scope(|s| {
        let workers: Vec<_> = (0..SYNC_THREADS.min(paths.len()))
            .map(|_| {
                s.spawn(|| loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(p) = paths.get(i) else {
                        return Ok(());
                    };
                    File::open(p).and_then(|h| h.sync_all()).at(p)?;
                })
            })
            .collect();
        workers.into_iter().try_for_each(|w| {
            w.join()
                .unwrap_or_else(|_| Err(Error::msg("internal error: an fsync thread panicked")))
        })
    })
}

/// fsyncs in flight at the commit: they mostly wait on the disk, not on a core.
const SYNC_THREADS: usize = 8;

pub(crate) fn sync_dir(d: &Path) -> Result<()> {
    File::open(d).and_then(|f| f.sync_all()).at(d)
}

/// A file being written front to back (an MCAP file, a TFRecord shard) that starts the kernel's
/// writeback of its bytes as it goes, a [`WRITE_BEHIND`] step behind the end, when the run
/// fsyncs (`fsync_on`). Without it a multi-GB file is all dirty pages when it is finished, and
/// its fsync (in the [`Syncer`], and for the last file before the commit) writes it all then:
/// ~1 s a GB here, in the run's tail with nothing left to overlap. With it the disk writes
/// while the cores compress, and the fsync waits for the last step's bytes. The start is
/// `sync_file_range(SYNC_FILE_RANGE_WRITE)`: it queues the pages and does not wait for them, and
/// durability still comes from the fsync alone.
pub struct WriteBehind {
    file: File,
    /// The position of the next write, and where the started range ends.
    pos: u64,
    started_to: u64,
    /// How far behind the end the writeback runs, and its step.
    step: u64,
    on: bool,
}

/// How far behind the end the writeback runs, and its step: a write may seek back to patch a
/// header (the `mcap` writer rewrites each 8 MiB chunk's), and a page rewritten after its
/// writeback started is only written twice, never lost; 32 MiB keeps that off the common path.
pub const WRITE_BEHIND: u64 = 32 << 20;

/// The step for a file written strictly front to back (Parquet: nothing is patched later), small
/// because such files are: a state-only convert writes ~0.5 MB of Parquet per 1,000 frames, and
/// with 32 MiB a split's 11 MB file was all still dirty at its fsync, 20 ms of the run's tail.
pub const WRITE_BEHIND_APPEND: u64 = 2 << 20;

impl WriteBehind {
    pub fn new(file: File) -> WriteBehind {
        WriteBehind::with_step(file, WRITE_BEHIND)
    }

    pub fn with_step(file: File, step: u64) -> WriteBehind {
        WriteBehind {
            file,
            pos: 0,
            started_to: 0,
            step: step.max(1),
            on: cfg!(target_os = "linux") && fsync_on(),
        }
    }

    /// Start the writeback of `started_to..pos - step` once that is a step long.
    fn start_behind(&mut self) -> std::io::Result<()> {
        let upto = self.pos.saturating_sub(self.step);
        if !self.on || upto < self.started_to + self.step {
            return Ok(());
        }
        #[cfg(target_os = "linux")]
        {
            use std::os::fd::AsRawFd;
            let len = upto - self.started_to;
            // SAFETY: a plain syscall on our own open descriptor; no memory is passed.
            let r = unsafe {
                libc::sync_file_range(
                    self.file.as_raw_fd(),
                    self.started_to as libc::off64_t,
                    len as libc::off64_t,
                    libc::SYNC_FILE_RANGE_WRITE,
                )
            };
            if r != 0 {
                let e = std::io::Error::last_os_error();
                match e.raw_os_error() {
                    // A file system or descriptor without it: the fsync does the work, as before.
                    Some(libc::EINVAL | libc::ESPIPE | libc::ENOSYS | libc::EOPNOTSUPP) => {
                        self.on = false;
                        return Ok(());
                    }
                    // EIO: the disk's answer now rather than at the fsync.
                    _ => return Err(e),
                }
            }
        }
        self.started_to = upto;
        Ok(())
    }
}

impl std::io::Write for WriteBehind {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        // Before the write, so that an error never follows bytes reported written.
        self.start_behind()?;
        let n = self.file.write(buf)?;
        self.pos += n as u64;
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

impl std::io::Seek for WriteBehind {
    fn seek(&mut self, p: std::io::SeekFrom) -> std::io::Result<u64> {
        self.pos = self.file.seek(p)?;
        Ok(self.pos)
    }
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;
    use std::io::Write;

    /// `cachestat(2)` (Linux 6.5; 451 on every architecture): a range's pages in the cache, and
    /// how many are dirty.
    fn dirty_pages(f: &File, off: u64, len: u64) -> (u64, u64) {
        use std::os::fd::AsRawFd;
        // struct cachestat_range { off, len } and struct cachestat { nr_cache, nr_dirty,
        // nr_writeback, nr_evicted, nr_recently_evicted }: all u64.
        let range = [off, len];
        let mut stat = [0u64; 5];
        // SAFETY: both pointers are to live arrays laid out as the kernel's structs.
        let r =
            unsafe { libc::syscall(451, f.as_raw_fd(), range.as_ptr(), stat.as_mut_ptr(), 0u32) };
        assert_eq!(r, 0, "cachestat: {}", std::io::Error::last_os_error());
        (stat[0], stat[1])
    }

    /// Written through `WriteBehind`, everything a step behind the end has left the dirty pages
    /// before any fsync, and the file holds exactly what was written.
    #[test]
    fn write_behind_starts_the_writeback_behind_the_end() {
        // MCAP's step, and Parquet's.
        for step in [WRITE_BEHIND, WRITE_BEHIND_APPEND] {
            starts_the_writeback_behind_the_end(step);
        }
    }

    fn starts_the_writeback_behind_the_end(step: u64) {
        let tmp = crate::testing::tempdir().unwrap();
        let dir = tmp.path();
        let path = dir.join("f");
        let file = File::create(&path).unwrap();
        // SAFETY: statfs into a zeroed struct of its own type.
        let mut sfs: libc::statfs = unsafe { std::mem::zeroed() };
        let c = std::ffi::CString::new(dir.to_str().unwrap()).unwrap();
        assert_eq!(unsafe { libc::statfs(c.as_ptr(), &mut sfs) }, 0);
        if sfs.f_type == libc::TMPFS_MAGIC {
            // tmpfs has no writeback to start: nothing to test.
            eprintln!("skipped: {} is on tmpfs", dir.display());
            return;
        }
        let mut w = WriteBehind {
            file,
            pos: 0,
            started_to: 0,
            step,
            on: true,
        };
        let block: Vec<u8> = (0..1 << 20).map(|i| (i % 251) as u8).collect();
        let steps = 4;
        for _ in 0..steps * (step >> 20) {
            w.write_all(&block).unwrap();
        }
        assert!(w.on, "sync_file_range was refused here");
        // The last write saw 4 steps less one MiB behind it: two steps started.
        assert_eq!(w.started_to, 2 * step, "step {step}");
        let (cached, dirty) = dirty_pages(&w.file, 0, w.started_to);
        assert!(cached > 0, "the pages just written are in the cache");
        assert_eq!(
            dirty, 0,
            "of {cached} pages started, {dirty} are still dirty"
        );
        drop(w);
        let back = std::fs::read(&path).unwrap();
        assert_eq!(back.len() as u64, steps * step);
        assert!(back.chunks(1 << 20).all(|c| c == &block[..]));
    }

    /// The commit's fsync of many files: all of them done, and a file that cannot be synced
    /// (gone here) is an error naming it, whichever thread met it.
    #[test]
    fn sync_files_syncs_every_file_and_names_a_failure() {
        let tmp = crate::testing::tempdir().unwrap();
        let paths: Vec<PathBuf> = (0..40).map(|i| tmp.path().join(format!("f{i}"))).collect();
        for p in &paths {
            std::fs::write(p, vec![1u8; 10_000]).unwrap();
        }
        sync_files(&paths).unwrap();
        sync_files(&[]).unwrap();
        std::fs::remove_file(&paths[27]).unwrap();
        let e = sync_files(&paths).unwrap_err().to_string();
        assert!(e.contains("f27"), "{e}");
    }

    /// Where the call is refused (a character device here), the writes go on as before.
    #[test]
    fn write_behind_on_a_device_just_writes() {
        let file = std::fs::OpenOptions::new()
            .write(true)
            .open("/dev/null")
            .unwrap();
        let mut w = WriteBehind {
            file,
            pos: 0,
            started_to: 0,
            step: WRITE_BEHIND,
            on: true,
        };
        let block = vec![7u8; 1 << 20];
        for _ in 0..3 * (WRITE_BEHIND >> 20) {
            w.write_all(&block).unwrap();
        }
        assert!(
            !w.on,
            "sync_file_range on /dev/null should be refused (ESPIPE)"
        );
        assert_eq!(w.pos, 3 * WRITE_BEHIND);
    }
}
