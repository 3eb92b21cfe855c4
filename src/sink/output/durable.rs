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

/// A file being written front to back (an MCAP file, a Parquet table, a TFRecord shard) whose
/// bytes are made durable as it goes, when the run fsyncs (`fsync_on`): every [`WRITE_BEHIND`]
/// step, a helper thread `fdatasync`s what has been written so far, while the writer goes on.
/// The commit's fsync of the finished file then has only the bytes since the last of those
/// left. Why a flush and not only a started writeback (`sync_file_range`, which this did
/// before): on this machine's virtual disk, an fsync costs ~1.4 ms a MB of everything written
/// since the last flush, however long ago the kernel wrote the pages back (11 MB, writeback
/// started and 0.5 s waited: 12-17 ms; without: 13-14 ms; with two flushes on the way: 5.7 ms;
/// docs/BENCHMARKS.md). A flush pays that while the cores still have work. Durability itself
/// still comes from the commit's fsync alone; the helper's first error is the next write's, or
/// [`WriteBehind::finish`]'s, never lost (a later open of the file would not see it).
pub struct WriteBehind {
    file: File,
    /// The position of the next write, and where the last flush was asked for.
    pos: u64,
    asked_at: u64,
    step: u64,
    on: bool,
    helper: Option<Helper>,
}

/// The flushing thread: a request at most queued (one queued flush covers every byte written
/// before it starts), and its first error as its result.
struct Helper {
    ask: std::sync::mpsc::SyncSender<()>,
    done: std::thread::JoinHandle<std::io::Result<()>>,
}

/// How often the written bytes are flushed: an MCAP file's 32 MiB is ~4 of its 8 MiB chunks, ~60
/// frames with images, a flush of ~45 ms on the helper every few seconds of compressing.
pub const WRITE_BEHIND: u64 = 32 << 20;

/// The step for the small files of a state-only run: a split's Parquet frames file (~0.5 MB per
/// 1,000 frames) arrives a row group (~3.5 MB) at a time, and with the 32 MiB step it was all
/// still unflushed at the commit, 15-22 ms of the run's tail.
pub const WRITE_BEHIND_APPEND: u64 = 2 << 20;

/// An fsync that the file cannot have: the commit's fsync is then the only one, as without.
fn unsupported(e: &std::io::Error) -> bool {
    matches!(
        e.raw_os_error(),
        Some(libc::EINVAL | libc::EROFS | libc::ENOSYS | libc::EOPNOTSUPP)
    )
}

impl WriteBehind {
    pub fn new(file: File) -> WriteBehind {
        WriteBehind::with_step(file, WRITE_BEHIND)
    }

    pub fn with_step(file: File, step: u64) -> WriteBehind {
        WriteBehind {
            file,
            pos: 0,
            asked_at: 0,
            step: step.max(1),
            on: fsync_on(),
            helper: None,
        }
    }

    /// Ask for a flush once a step has been written since the last ask; report the helper's
    /// error if it has stopped on one.
    fn flush_behind(&mut self) -> std::io::Result<()> {
        if !self.on || self.pos < self.asked_at + self.step {
            return Ok(());
        }
        if self.helper.is_none() {
            let dup = self.file.try_clone()?;
            let (ask, asked) = std::sync::mpsc::sync_channel::<()>(1);
            let done = std::thread::spawn(move || {
                for () in asked {
                    match dup.sync_data() {
                        Err(e) if unsupported(&e) => return Ok(()),
                        r => r?,
                    }
                }
                Ok(())
            });
            self.helper = Some(Helper { ask, done });
        }
        let helper = self.helper.as_ref().expect("just started");
        match helper.ask.try_send(()) {
            // Full: the queued flush starts after these bytes were written, and covers them.
            Ok(()) | Err(std::sync::mpsc::TrySendError::Full(())) => {}
            // The helper has stopped: on an error (returned here) or an unsupported fsync.
            Err(std::sync::mpsc::TrySendError::Disconnected(())) => {
                self.on = false;
                self.finish_helper()?;
            }
        }
        self.asked_at = self.pos;
        Ok(())
    }

    fn finish_helper(&mut self) -> std::io::Result<()> {
        let Some(Helper { ask, done }) = self.helper.take() else {
            return Ok(());
        };
        drop(ask);
        done.join()
            .unwrap_or_else(|_| Err(std::io::Error::other("the flushing thread panicked")))
    }

    /// The file, once the helper's flushes are over: their first error, if any, is returned
    /// here. Call it when the last byte is written; the commit's fsync follows. (A writer
    /// dropped unfinished, on an error elsewhere, leaves its helper to end on its own.)
    pub fn finish(mut self) -> std::io::Result<File> {
        self.finish_helper()?;
        Ok(self.file)
    }
}

impl std::io::Write for WriteBehind {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        // Before the write, so that an error never follows bytes reported written.
        self.flush_behind()?;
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

    /// Written through `WriteBehind`, every byte written before its last ask for a flush has
    /// left the dirty pages once it is finished, before any fsync of ours (this machine keeps
    /// dirty pages for 600 s), and the file holds exactly what was written.
    #[test]
    fn write_behind_flushes_the_file_as_it_is_written() {
        // MCAP's step, and Parquet's.
        for step in [WRITE_BEHIND, WRITE_BEHIND_APPEND] {
            flushes_as_it_is_written(step);
        }
    }

    fn flushes_as_it_is_written(step: u64) {
        let tmp = crate::testing::tempdir().unwrap();
        let dir = tmp.path();
        let path = dir.join("f");
        let file = File::create(&path).unwrap();
        // SAFETY: statfs into a zeroed struct of its own type.
        let mut sfs: libc::statfs = unsafe { std::mem::zeroed() };
        let c = std::ffi::CString::new(dir.to_str().unwrap()).unwrap();
        assert_eq!(unsafe { libc::statfs(c.as_ptr(), &mut sfs) }, 0);
        if sfs.f_type == libc::TMPFS_MAGIC {
            // tmpfs has no writeback: nothing to test.
            eprintln!("skipped: {} is on tmpfs", dir.display());
            return;
        }
        let mut w = WriteBehind::with_step(file, step);
        w.on = true;
        let block: Vec<u8> = (0..1 << 20).map(|i| (i % 251) as u8).collect();
        let steps = 4;
        for _ in 0..steps * (step >> 20) {
            w.write_all(&block).unwrap();
        }
        assert!(w.on, "the flushes were refused here");
        // Asked before the writes at 1, 2 and 3 steps; the last step's writes come after.
        assert_eq!(w.asked_at, 3 * step, "step {step}");
        let asked = w.asked_at;
        let file = w.finish().unwrap();
        let (cached, dirty) = dirty_pages(&file, 0, asked);
        assert!(cached > 0, "the pages just written are in the cache");
        assert_eq!(
            dirty, 0,
            "of {cached} pages asked to be flushed, {dirty} are still dirty"
        );
        drop(file);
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

    /// Where a flush is refused (a character device here), the writes go on as before and
    /// finishing is no error: the commit's fsync is the only one then.
    #[test]
    fn write_behind_on_a_device_just_writes() {
        let file = std::fs::OpenOptions::new()
            .write(true)
            .open("/dev/null")
            .unwrap();
        let mut w = WriteBehind::with_step(file, WRITE_BEHIND_APPEND);
        w.on = true;
        let block = vec![7u8; 1 << 20];
        for _ in 0..3 * (WRITE_BEHIND_APPEND >> 20) {
            w.write_all(&block).unwrap();
        }
        assert_eq!(w.pos, 3 * WRITE_BEHIND_APPEND);
        assert!(w.helper.is_some() || !w.on, "a flush was asked for");
        w.finish().unwrap();
    }
}
