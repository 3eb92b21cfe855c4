//! Where frames come from: CALVIN's own npz layout, or our MCAP read back. Both yield the same
//! [`Dataset`]: splits of episodes (sorted by start) with their annotations; frames are read an
//! episode at a time through [`Split::for_each_chunk`], so every sink and derivation runs the same
//! code whatever the source.

pub mod calvin;
pub mod describe;
pub mod http;
pub mod mcap;
pub mod parquet;
pub mod skip;
pub mod zip;
pub mod zipfmt;

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::model::{Annotation, Episode, Frame, Scene};
pub use calvin::side::TaskEmbedding;

pub const SPLITS: [&str; 2] = ["training", "validation"];
pub const DEFAULT_LANG: &str = "lang_annotations";

/// Where a split's frames are stored.
#[derive(Debug)]
pub enum FrameStore {
    /// A CALVIN folder of `episode_XXXXXXX.npz`.
    Npz(PathBuf),
    /// Our MCAP: for each episode (by index), its slice files `(first, last, path)` in order.
    Mcap(Vec<Vec<(u64, u64, PathBuf)>>),
    /// Our Parquet: the split's `part-NNNNN.parquet` files.
    Parquet(Vec<PathBuf>),
}

/// How a DATASET is read: built once by the cli from its flags (`--scene`, `--sha256`,
/// `--stream-memory-mb`, `--connections`, `--cache`, `--state-prefix`), completed by the
/// pipeline for a pipe (where it spills, whether its bar shows), and handed to
/// [`Dataset::open`] and down to the readers that use it. One value passed down, not
/// process-wide settings: what a run reads with is what its caller gave.
#[derive(Debug, Clone)]
pub struct ReadOptions {
    /// `--scene`: the scene of training splits whose `scene_info.npy` is missing.
    pub scene: Option<Scene>,
    /// `--sha256` (lowercase hex): the digest the bytes of DATASET `-` must have.
    pub sha256: Option<String>,
    /// `--stream-memory-mb`, in bytes: what DATASET `-` may hold in memory.
    pub stream_memory: u64,
    /// Where DATASET `-` spills state rows past half of `stream_memory` (the folder that holds
    /// OUT's staging); `None` for a command without OUT.
    pub spill_dir: Option<PathBuf>,
    /// No progress bar while an archive is read (a pipe's, or a URL's fetching).
    pub quiet: bool,
    /// `--connections`: range requests in flight for a URL.
    pub connections: usize,
    /// `--cache`: where a URL's bytes are kept (default: the user's cache folder).
    pub cache: Option<PathBuf>,
    /// `--state-prefix`: a URL's frames' state vectors read from the first bytes of each member.
    pub state_prefix: bool,
}

impl Default for ReadOptions {
    /// The flags' defaults.
    fn default() -> ReadOptions {
        ReadOptions {
            scene: None,
            sha256: None,
            stream_memory: 512 << 20,
            spill_dir: None,
            quiet: false,
            connections: 8,
            cache: None,
            state_prefix: false,
        }
    }
}

impl ReadOptions {
    /// Spill beside `out` (where its staging folder goes): its nearest existing ancestor.
    pub fn spill_beside(&mut self, out: &Path) {
        let abs = std::path::absolute(out).unwrap_or(out.to_path_buf());
        let mut dir = abs.parent().map(Path::to_path_buf);
        while let Some(d) = &dir {
            if d.is_dir() {
                break;
            }
            dir = d.parent().map(Path::to_path_buf);
        }
        self.spill_dir = dir;
    }
}

/// Frames read per parallel batch: bounds memory, keeps both cores busy.
pub const CHUNK: u64 = 2048;

#[derive(Debug)]
pub struct LangFolder {
    pub name: String,
    pub annotations: Vec<Annotation>,
    /// Width D of `language.emb`, if the file has embeddings.
    pub emb_dim: Option<usize>,
    /// `embeddings.npy` (validation): per-task instruction embeddings.
    pub task_embeddings: Option<(usize, Vec<TaskEmbedding>)>,
}

#[derive(Debug)]
pub struct Split {
    pub name: String,
    pub dir: PathBuf,
    /// `ep_start_end_ids.npy` rows as stored.
    pub rows: Vec<(u64, u64)>,
    /// Episodes sorted by start frame; `index` is the position here.
    pub episodes: Vec<Episode>,
    pub ep_lens: Option<Vec<i64>>,
    pub scene_info: Option<Vec<(Scene, u64, u64)>>,
    pub lang: Vec<LangFolder>,
    pub has_statistics: bool,
    /// Frame ids of the `episode_*.npz` files present, sorted.
    pub frame_files: Vec<u64>,
    /// Side-file problems: any one makes the dataset unusable for a strict run.
    pub problems: Vec<Error>,
    /// Frames inside episodes with no npz file, as inclusive id ranges (bounded by the files
    /// present, whatever an episode range claims): an error, or cut out with `--skip-bad`.
    pub missing: Vec<(u64, u64)>,
    /// Side-file defects a run survives but `validate` reports (an unparseable
    /// statistics.yaml: copied into the MCAP as it is, used by nothing else).
    pub warnings: Vec<Error>,
    /// Harmless oddities worth telling (an `ep_lens.npy` that disagrees, ...).
    pub notes: Vec<String>,
    /// What a truncated archive lacks (a side file that did not arrive, a split whose scene is
    /// unknown): an error naming `--skip-bad`, and with it a line of `problems.json`.
    pub incomplete: Vec<Error>,
    pub store: FrameStore,
    /// Where an npz store's files are (a folder, an archive, a pipe).
    pub tree: calvin::Tree,
}

#[derive(Debug)]
pub struct Dataset {
    pub root: PathBuf,
    pub splits: Vec<Split>,
}

impl Split {
    /// What identifies the split's frames whatever form it was read from (CALVIN, our Parquet,
    /// our MCAP): its name and episodes (ranges and scenes), as xxh3-64 hex. `windows` and
    /// `stats` record it, so that a training reader can tell stats of another dataset.
    pub fn episodes_fingerprint(&self) -> String {
        use std::hash::Hasher;
        let mut h = twox_hash::XxHash3_64::new();
        h.write(format!("calvin-tool split v1\n{}\n", self.name).as_bytes());
        for e in &self.episodes {
            h.write(format!("{} {} {}\n", e.start, e.end, e.scene.letter()).as_bytes());
        }
        format!("{:016x}", h.finish())
    }

    /// Episode containing `frame` (binary search over sorted episodes).
    pub fn episode_of(&self, frame: u64) -> Option<&Episode> {
        let i = self.episodes.partition_point(|e| e.start <= frame);
        self.episodes[..i].last().filter(|e| e.contains(frame))
    }

    pub fn lang_folder(&self, name: &str) -> Option<&LangFolder> {
        self.lang.iter().find(|l| l.name == name)
    }

    /// npz files outside every episode (CALVIN's ABCD has four).
    pub fn stray_frames(&self) -> Vec<u64> {
        self.frame_files
            .iter()
            .copied()
            .filter(|&f| self.episode_of(f).is_none())
            .collect()
    }

    /// Ids of the npz files inside episodes: bounded by the folder listing, whatever the
    /// ranges claim (an episode "ending" at 2^63 costs nothing here).
    pub fn present_frames(&self) -> Vec<u64> {
        self.frame_files
            .iter()
            .copied()
            .filter(|&f| self.episode_of(f).is_some())
            .collect()
    }

    /// Frames of an episode with no npz file.
    pub fn missing_frames(&self, ep: &Episode) -> u64 {
        if !matches!(self.store, FrameStore::Npz(_)) {
            return 0;
        }
        let lo = self.frame_files.partition_point(|&f| f < ep.start);
        let hi = self.frame_files.partition_point(|&f| f <= ep.end);
        ep.len() - (hi - lo) as u64
    }

    /// Frame-id ranges between consecutive episodes (inclusive), where the folder has none.
    pub fn gaps(&self) -> Vec<(u64, u64)> {
        self.episodes
            .windows(2)
            .filter(|w| w[1].start > w[0].end + 1)
            .map(|w| (w[0].end + 1, w[1].start - 1))
            .collect()
    }

    /// Frames of all episodes (saturating: a lying range must not overflow a report).
    pub fn frame_count(&self) -> u64 {
        self.episodes
            .iter()
            .fold(0u64, |n, e| n.saturating_add(e.len()))
    }

    /// One error per missing range, naming its first file.
    pub fn missing_errors(&self) -> Vec<Error> {
        self.missing
            .iter()
            .map(|&(a, b)| {
                let more = if b > a {
                    format!(
                        " (and the {} frames after it, through episode_{b:07}.npz)",
                        b - a
                    )
                } else {
                    String::new()
                };
                Error::new(
                    calvin::npz::frame_file(&self.dir, a),
                    format!("missing frame file{more}"),
                )
            })
            .collect()
    }
}

/// What `windows`, `stats` or `split` wrote into a folder that holds no frames (no CALVIN
/// split, no Parquet, no MCAP): `Some("calvin-tool's windows and stats output")`.
fn derived_only(path: &Path) -> Option<String> {
    let found: Vec<&str> = [
        ("windows/features.json", "windows"),
        ("stats.json", "stats"),
        ("splits/manifest.json", "split"),
    ]
    .iter()
    .filter(|(f, _)| path.join(f).is_file())
    .map(|&(_, c)| c)
    .collect();
    (!found.is_empty()).then(|| format!("calvin-tool's {} output", found.join(", ")))
}

impl Dataset {
    /// Open and require a consistent dataset: no side-file problem, no missing frame.
    pub fn open(path: &Path, opts: &ReadOptions) -> Result<Dataset> {
        let ds = Dataset::open_lenient(path, opts)?;
        ds.require_clean(true)?;
        Ok(ds)
    }

    /// Open for a command that reads frames. With `skip_bad`, frames that are missing or whose
    /// `keys` members do not decode are left out and every episode is cut around them
    /// ([`skip::cut_bad`]); side-file problems are errors either way.
    pub fn open_frames(
        path: &Path,
        skip_bad: bool,
        keys: &[calvin::npz::Key],
        quiet: bool,
        opts: &ReadOptions,
    ) -> Result<(Dataset, Vec<skip::Problem>)> {
        if !skip_bad {
            return Ok((Dataset::open(path, opts)?, Vec::new()));
        }
        let mut ds = Dataset::open_lenient(path, opts)?;
        ds.require_clean(false)?;
        let problems = skip::cut_bad(&mut ds, keys, quiet)?;
        Ok((ds, problems))
    }

    fn require_clean(&self, frames_too: bool) -> Result<()> {
        if frames_too {
            if let Some(e) = self.truncation_error() {
                return Err(e);
            }
        }
        let missing: Vec<Error> = if frames_too {
            self.splits
                .iter()
                .flat_map(|s| s.missing_errors())
                .collect()
        } else {
            Vec::new()
        };
        let incomplete: Vec<&Error> = if frames_too {
            self.splits
                .iter()
                .flat_map(|s| s.incomplete.iter())
                .collect()
        } else {
            Vec::new()
        };
        let mut problems = self
            .splits
            .iter()
            .flat_map(|s| s.problems.iter())
            .chain(incomplete)
            .chain(missing.iter());
        if let Some(first) = problems.next() {
            let more = problems.count();
            let tail = if more > 0 {
                format!(" (and {more} more problems)")
            } else {
                String::new()
            };
            return Err(Error {
                path: first.path.clone(),
                detail: format!(
                    "{}{tail}; run `calvin-tool validate` for the full report",
                    first.detail
                ),
                advised: true,
            });
        }
        Ok(())
    }

    /// Open, collecting side-file problems instead of failing on them: a CALVIN root or split
    /// folder, our Parquet output (`OUT` of `convert`), or our MCAP (a `.mcap` or a folder of them).
    pub fn open_lenient(path: &Path, opts: &ReadOptions) -> Result<Dataset> {
        if path == Path::new("-") {
            let tree = calvin::Tree::Stream(zip::open_stdin(opts)?);
            let ds = calvin::open_archive(&tree, None, opts)?;
            ds.check_names()?;
            return Ok(ds);
        }
        if http::is_url(path) {
            let tree = calvin::Tree::Zip(zip::open_url(path, opts)?);
            let ds = calvin::open_archive(&tree, None, opts)?;
            ds.check_names()?;
            return Ok(ds);
        }
        if std::fs::symlink_metadata(path).is_err() {
            // A folder inside an archive (`task_D_D.zip/task_D_D/validation`), as our manifests
            // name an archive's dataset.
            if let Some(archive) = path.ancestors().skip(1).find(|a| a.is_file()) {
                if zip::is_zip(archive) {
                    let tree = calvin::Tree::Zip(zip::open_archive(archive)?);
                    let ds = calvin::open_archive(&tree, Some(path), opts)?;
                    ds.check_names()?;
                    return Ok(ds);
                }
            }
            return Err(Error::new(path, "does not exist"));
        }
        if let Some(kind) = crate::fsx::special_kind(path) {
            return Err(Error::new(
                path,
                format!("is {kind}, not a file or folder: to read a zip archive arriving through a pipe, give DATASET - (cat PIPE | calvin-tool ... -)"),
            ));
        }
        let calvin_folder = std::iter::once(path.to_path_buf())
            .chain(SPLITS.iter().map(|s| path.join(s)))
            .any(|d| d.join("ep_start_end_ids.npy").is_file());
        if !calvin_folder {
            if let Some(archive) = zip::archive_of(path)? {
                let tree = calvin::Tree::Zip(zip::open_archive(&archive)?);
                let ds = calvin::open_archive(&tree, None, opts)?;
                ds.check_names()?;
                return Ok(ds);
            }
        }
        if path.is_file() && path.extension().is_none_or(|e| e != "mcap") {
            let name = path
                .file_name()
                .map_or(String::new(), |n| n.to_string_lossy().into_owned());
            let parent = path
                .parent()
                .filter(|p| !p.as_os_str().is_empty())
                .unwrap_or(Path::new("."));
            let zip_named = path
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("zip"));
            let hint = if zip_named {
                "not a zip archive (it does not start with a zip header): a CALVIN download is read as the .zip file it came as; check the file, or download it again".to_string()
            } else if calvin::npz::frame_id(&name).is_some() {
                format!(
                    "one frame of a split: give its folder ({}) or the dataset root",
                    parent.display()
                )
            } else {
                "a file: give a CALVIN dataset root or split folder, one of its zip archives, our Parquet output, or our MCAP (a .mcap file or a folder of them)".to_string()
            };
            return Err(Error::new(path, format!("is {hint}")));
        }
        // A CALVIN split marker first: looking for MCAP files would list a folder of 500k npz.
        let calvin_marker = std::iter::once(path.to_path_buf())
            .chain(SPLITS.iter().map(|s| path.join(s)))
            .any(|d| d.join("ep_start_end_ids.npy").is_file());
        let ds = if calvin_marker {
            calvin::open(path, opts)
        } else if parquet::is_parquet_output(path) {
            parquet::open(path)
        } else if mcap::is_mcap_input(path) {
            mcap::open(path)
        } else if SPLITS.iter().any(|s| {
            path.join("calvin")
                .join(s)
                .join("ep_start_end_ids.npy")
                .is_file()
        }) {
            // A convert OUT holding `--to calvin`'s output (and no Parquet): its CALVIN dataset.
            calvin::open(&path.join("calvin"), opts)
        } else if let Some(what) = derived_only(path) {
            return Err(Error::new(
                path,
                format!("holds only {what}, which keep no frames: give the DATASET it was made from, or write the frames here first with `calvin-tool convert DATASET --out {}` (our Parquet and MCAP are a DATASET)", path.display()),
            ));
        } else {
            calvin::open(path, opts)
        }?;
        ds.check_names()?;
        Ok(ds)
    }

    /// A truncated archive, told as the user needs it: where it ends, the last complete frame
    /// of each split, the frames and side files missing, and `--skip-bad`.
    pub fn truncation_error(&self) -> Option<Error> {
        let t = self.splits.first()?.tree.truncation()?;
        let mut parts = vec![format!("truncated: {}", t.detail)];
        for s in &self.splits {
            let last = s
                .frame_files
                .last()
                .map_or(String::new(), |f| format!(" (the last episode_{f:07}.npz)"));
            let missing: u64 = s.missing.iter().map(|&(a, b)| b - a + 1).sum();
            let mut p = format!("{}: {} frames complete{last}", s.name, s.frame_files.len());
            if let Some(&(a, b)) = s.missing.first() {
                p += &format!(
                    ", {missing} frames of its recordings missing (first episode_{a:07}.npz{})",
                    if b > a {
                        format!(" to episode_{b:07}.npz")
                    } else {
                        String::new()
                    }
                );
            }
            for e in &s.incomplete {
                let name = e
                    .path
                    .as_ref()
                    .and_then(|p| p.strip_prefix(&s.dir).ok())
                    .map_or(String::new(), |p| p.display().to_string());
                p += &format!("; {name} {}", e.detail);
            }
            parts.push(p);
        }
        let root = match &self.splits[0].tree {
            calvin::Tree::Zip(z) => z.path.clone(),
            _ => PathBuf::from("<stdin>"),
        };
        Some(Error::new(
            root,
            format!(
                "{}. Run with --skip-bad to use the complete members (problems.json lists the rest)",
                parts.join(". ")
            ),
        ))
    }

    /// Split and language-folder names become folders of OUT (`frames/split=NAME`,
    /// `windows/NAME`, `lerobot/NAME`, ...). Our MCAP and Parquet carry them as data, so a
    /// hostile file could name `../../x` or `/etc`: every source's names are checked here, once.
    fn check_names(&self) -> Result<()> {
        for s in &self.splits {
            crate::fsx::check_name("split", &s.name).map_err(|e| Error::new(&self.root, e))?;
            for l in &s.lang {
                crate::fsx::check_name("language folder", &l.name)
                    .map_err(|e| Error::new(&self.root, e))?;
            }
        }
        Ok(())
    }

    /// The dataset's path as manifests record it (absolute; inside an archive, the archive's
    /// real path and the folder in it): what `merge` opens again.
    pub fn source_path(&self) -> PathBuf {
        let abs = |p: &Path| std::fs::canonicalize(p).unwrap_or(p.to_path_buf());
        match self.splits.first().map(|s| &s.tree) {
            Some(calvin::Tree::Zip(z)) => {
                let inner = self.root.strip_prefix(&z.path).unwrap_or(Path::new(""));
                abs(&z.path).join(inner)
            }
            Some(calvin::Tree::Stream(_)) => self.root.clone(),
            _ => abs(&self.root),
        }
    }

    pub fn split(&self, name: &str) -> Option<&Split> {
        self.splits.iter().find(|s| s.name == name)
    }

    /// The splits named (all present when none is).
    pub fn select(&self, names: &[String]) -> Result<Vec<&Split>> {
        if names.is_empty() {
            return Ok(self.splits.iter().collect());
        }
        names
            .iter()
            .map(|n| {
                self.split(n)
                    .ok_or_else(|| Error::new(&self.root, format!("no split {n:?} here")))
            })
            .collect()
    }
}

impl Split {
    /// All frames of one episode, in order; `progress` hears how many arrived.
    #[cfg(test)]
    pub fn episode_frames(
        &self,
        ep: &Episode,
        mut progress: impl FnMut(u64),
    ) -> Result<Vec<Frame>> {
        let mut frames = Vec::with_capacity(ep.len() as usize);
        self.for_each_chunk(ep, |c| {
            frames.extend_from_slice(c);
            progress(c.len() as u64);
            Ok(())
        })?;
        Ok(frames)
    }

    /// Hand the frames of `ep` to `f` in order, a bounded chunk at a time.
    pub fn for_each_chunk(
        &self,
        ep: &Episode,
        f: impl FnMut(&[Frame]) -> Result<()>,
    ) -> Result<()> {
        self.for_each_chunk_of(ep, CHUNK, f)
    }

    /// [`Split::for_each_chunk`] with chunks of at most `chunk` frames (tests use small ones).
    pub fn for_each_chunk_of(
        &self,
        ep: &Episode,
        chunk: u64,
        f: impl FnMut(&[Frame]) -> Result<()>,
    ) -> Result<()> {
        self.for_each_chunk_in(ep, ep.start, ep.end, chunk, f)
    }

    /// Frames `first..=last` of `ep` (clamped to it), a chunk at a time: what a shard reads.
    pub fn for_each_chunk_in(
        &self,
        ep: &Episode,
        first: u64,
        last: u64,
        chunk: u64,
        f: impl FnMut(&[Frame]) -> Result<()>,
    ) -> Result<()> {
        self.for_each_chunk_read_by(ep, first, last, chunk, calvin::Tree::read_frame, f)
    }

    /// As `for_each_chunk_in`, npz frames read by `read`: `Tree::read_frame` (exact), or
    /// `Tree::state_hint` (from a release zip without inflating each member whole) for what a
    /// writer needs before the frames themselves and checks against them as it reads them.
    pub fn for_each_chunk_read_by(
        &self,
        ep: &Episode,
        first: u64,
        last: u64,
        chunk: u64,
        read: fn(&calvin::Tree, &Path, u64) -> Result<Frame>,
        mut f: impl FnMut(&[Frame]) -> Result<()>,
    ) -> Result<()> {
        let chunk = chunk.max(1);
        let (first, last) = (first.max(ep.start), last.min(ep.end));
        if first > last {
            return Ok(());
        }
        let inside = |fr: &Frame| first <= fr.frame && fr.frame <= last;
        crate::cancel::check()?;
        match &self.store {
            FrameStore::Npz(dir) => {
                let mut start = first;
                while start <= last {
                    let end = (start + chunk - 1).min(last);
                    // A remote archive fetches this chunk and the next ahead (no-op on disk).
                    self.tree
                        .will_need(dir, start, (end + chunk).min(last), start == first);
                    let frames: Vec<Frame> = (start..=end)
                        .into_par_iter()
                        // A bug tripped by one frame is an error naming that frame's file.
                        .map(|i| {
                            let p = calvin::npz::frame_file(dir, i);
                            crate::error::catch(&p, || read(&self.tree, dir, i))
                        })
                        .collect::<Result<_>>()?;
                    f(&frames)?;
                    crate::cancel::check()?;
                    start = end + 1;
                }
                Ok(())
            }
            FrameStore::Parquet(parts) => {
                let mut frames = parquet::read_episode(parts, ep)?;
                frames.retain(inside);
                frames.chunks(chunk as usize).try_for_each(f)
            }
            FrameStore::Mcap(eps) => {
                let slices = eps
                    .get(ep.index)
                    .ok_or_else(|| Error::msg(format!("episode {} has no MCAP file", ep.index)))?;
                for (a, z, path) in slices.iter().filter(|(a, z, _)| *a <= last && first <= *z) {
                    let mut frames = mcap::read_frames(path, ep.scene, *a, *z)?;
                    frames.retain(inside);
                    for c in frames.chunks(chunk as usize) {
                        f(c)?;
                    }
                }
                Ok(())
            }
        }
    }
}

impl Split {
    /// A fingerprint of what a run reads of the split: the bytes of its side files and of the
    /// language folders' files, and the name, size and modification time of each frame file in
    /// `ranges` (inclusive frame ids; every file of an MCAP/Parquet store). A shard records it for
    /// its own frames; `merge` computes it again from the source as it is then and requires it
    /// equal, so a source changed between array tasks is refused, while a frame repaired before
    /// its failed shard is rerun is not. One `stat` per frame file (in parallel), no frame read.
    /// Files are named relative to the split (what the data is), never by the path the dataset
    /// was opened as (how it was named).
    pub fn fingerprint(&self, ranges: &[(u64, u64)]) -> String {
        use std::hash::Hasher;
        use std::os::unix::fs::MetadataExt;
        let meta = |p: &Path| -> (u64, i64, i64) {
            std::fs::metadata(p).map_or((u64::MAX, 0, 0), |m| (m.len(), m.mtime(), m.mtime_nsec()))
        };
        let mut h = twox_hash::XxHash3_64::new();
        let mut item = |name: &str, a: u64, b: i64, c: i64| {
            h.write(name.as_bytes());
            h.write(&[0]);
            h.write(&a.to_le_bytes());
            h.write(&b.to_le_bytes());
            h.write(&c.to_le_bytes());
        };
        let files: Vec<PathBuf> = match &self.store {
            // An archive: its size and modification time stand for every member.
            FrameStore::Npz(_) if self.tree.is_archive() => match &self.tree {
                calvin::Tree::Zip(z) => vec![z.path.clone()],
                _ => Vec::new(),
            },
            FrameStore::Npz(dir) => {
                let mut side: Vec<PathBuf> = std::fs::read_dir(dir)
                    .into_iter()
                    .flatten()
                    .flatten()
                    .map(|e| e.path())
                    .filter(|p| p.extension().is_some_and(|x| x == "npy" || x == "yaml"))
                    .collect();
                for l in &self.lang {
                    side.extend(
                        std::fs::read_dir(dir.join(&l.name))
                            .into_iter()
                            .flatten()
                            .flatten()
                            .map(|e| e.path()),
                    );
                }
                side.sort();
                for p in &side {
                    let bytes = crate::fsx::read_input(p).unwrap_or_default();
                    let (len, ..) = meta(p);
                    // Named inside the split, not by the path DATASET was given as: a shard
                    // run on `fixtures/mini_D` and a merge reopening its absolute path read the
                    // same files.
                    item(
                        &p.strip_prefix(dir).unwrap_or(p).to_string_lossy(),
                        len,
                        0,
                        twox_hash::XxHash3_64::oneshot(&bytes) as i64,
                    );
                }
                self.frame_files
                    .iter()
                    .filter(|&&f| ranges.iter().any(|&(a, b)| a <= f && f <= b))
                    .map(|&f| calvin::npz::frame_file(dir, f))
                    .collect()
            }
            FrameStore::Mcap(eps) => {
                let mut v: Vec<PathBuf> = eps.iter().flatten().map(|(_, _, p)| p.clone()).collect();
                v.sort();
                v.dedup();
                v
            }
            FrameStore::Parquet(parts) => parts.clone(),
        };
        let metas: Vec<(u64, i64, i64)> = files.par_iter().map(|p| meta(p)).collect();
        for (p, (a, b, c)) in files.iter().zip(metas) {
            item(
                &p.file_name().unwrap_or_default().to_string_lossy(),
                a,
                b,
                c,
            );
        }
        format!("{:016x}", h.finish())
    }
}
