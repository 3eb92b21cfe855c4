//! The convert pipeline: a source (any [`Dataset`]: CALVIN, our Parquet, our MCAP) -> the frame
//! model -> sinks, inside the output transaction.
//!
//! [`run`] opens the source with the npz members its sinks need, selects the splits, plans the
//! shard (cut only where every sink may be cut), begins the transaction (lock, staging, `--force`
//! replacing only the sinks' targets), hands every split to every sink through a [`Feed`] (which
//! owns the reading threads and parallel writers, `super::stream`), then the run-wide files,
//! `problems.json` and the manifest, and commits. A failure anywhere leaves OUT as it was.

use std::path::{Path, PathBuf};

use serde_json::{json, Map, Value};

use super::shard::{self, Cuts, Plan};
use super::stream;
use super::CONVERT as SPEC;
use crate::error::{Error, Result};
use crate::model::{conventions, BlockOrder, Piece};
use crate::schema::DiffDirection;
use crate::sink::output::Output;
use crate::sink::{Feed, RowsFn, Sink, Written};
use crate::source::calvin::npz::Key;
use crate::source::{FrameStore, ReadOptions, Split, DEFAULT_LANG};

/// One convert run, as the command parsed it.
pub struct Request {
    pub dataset: PathBuf,
    pub out: PathBuf,
    /// Splits to convert (empty: all present).
    pub splits: Vec<String>,
    pub lang_folder: String,
    pub skip_bad: bool,
    pub num_shards: Option<usize>,
    pub shard_index: Option<usize>,
    pub force: bool,
    pub quiet: bool,
    /// How DATASET is read (the reading flags every command shares).
    pub read: ReadOptions,
    /// Everything that makes two shards parts of the same run, given the source path
    /// (`merge` requires it equal in all shards).
    pub identity: Box<dyn Fn(&str) -> Value>,
    /// The command's options as the manifest records them (after `counts`, in this order).
    pub options: Map<String, Value>,
}

/// What a sink sees of one split: the pipeline's reading half over this run's pieces of it.
struct SplitFeed<'a> {
    split: &'a Split,
    pieces: Vec<Piece>,
    quiet: bool,
    source: &'a str,
    shard: Option<shard::Shard>,
}

impl Feed for SplitFeed<'_> {
    fn split(&self) -> &Split {
        self.split
    }

    fn pieces(&self) -> &[Piece] {
        &self.pieces
    }

    fn bar(&self, total: u64, what: &str) -> indicatif::ProgressBar {
        crate::progress::bar(total, &format!("{} {what}", self.split.name), self.quiet)
    }

    fn source(&self) -> &str {
        self.source
    }

    fn shard(&self) -> Option<shard::Shard> {
        self.shard
    }

    fn rows(&self, order: BlockOrder, diff: DiffDirection, f: &mut RowsFn) -> Result<()> {
        stream::rows(self.split, &self.pieces, stream::PIPE_CHUNK, order, diff, f)
    }

    fn parallel(
        &self,
        n: usize,
        write: &(dyn Fn(usize) -> Result<Written> + Sync),
    ) -> Result<Vec<Written>> {
        stream::parallel(n, write)
    }
}

/// The npz members every sink needs, each once, in sink order.
fn keys(sinks: &[Box<dyn Sink>]) -> Vec<Key> {
    let mut keys: Vec<Key> = Vec::new();
    for k in sinks.iter().flat_map(|s| s.keys()) {
        if !keys.iter().any(|x| x.name == k.name) {
            keys.push(k);
        }
    }
    keys
}

/// Where a shard may cut the run: where every sink may (the positions all of them allow).
fn cuts(sinks: &[Box<dyn Sink>], splits: &[&Split]) -> Cuts {
    let mut allowed: Option<Vec<u64>> = None;
    for at in sinks.iter().filter_map(|s| s.cuts(splits)) {
        allowed = Some(match allowed {
            None => at,
            Some(prev) => prev.into_iter().filter(|p| at.contains(p)).collect(),
        });
    }
    allowed.map_or(Cuts::Anywhere, Cuts::At)
}

/// Convert `req.dataset` into `req.out` with `sinks` (in the order they write each split).
/// `Ok(false)`: a shard that was complete already (nothing to do).
pub fn run(req: &Request, mut sinks: Vec<Box<dyn Sink>>) -> Result<bool> {
    let keys = keys(&sinks);
    let super::Source {
        shard,
        ds,
        problems,
    } = super::Source::open(
        super::SourceArgs {
            dataset: &req.dataset,
            out: &req.out,
            quiet: req.quiet,
            skip_bad: req.skip_bad,
            num_shards: req.num_shards,
            shard_index: req.shard_index,
            read: &req.read,
        },
        &keys,
        false,
    )?;
    let splits = ds.select(&req.splits)?;
    if req.lang_folder != DEFAULT_LANG
        && !splits
            .iter()
            .any(|s| s.lang_folder(&req.lang_folder).is_some())
    {
        return Err(Error::new(
            &ds.root,
            format!("no split has a {} folder", req.lang_folder),
        ));
    }
    super::warn_notes(&splits);
    for s in sinks.iter_mut() {
        s.check(&splits)?;
    }
    // Converting OUT/mcap (or OUT/parquet) into the same OUT with --force would replace the very
    // files being read, once the run succeeds: refuse before reading a frame.
    if req.force {
        if let (Ok(src), Ok(dst)) = (ds.root.canonicalize(), req.out.canonicalize()) {
            if SPEC.owns.iter().any(|o| src.starts_with(dst.join(o))) {
                return Err(Error::new(
                    &req.dataset,
                    "is part of OUT's own convert output, which --force replaces: choose another --out",
                ));
            }
        }
    }
    let source = ds.source_path().display().to_string();
    let plan = shard.map(|sh| Plan::new(&splits, sh, &cuts(&sinks, &splits)));
    let sizes: Option<Vec<u64>> = plan
        .as_ref()
        .map(|p| p.bounds.windows(2).map(|w| w[1] - w[0]).collect());
    for s in &sinks {
        s.planned(sizes.as_deref())?;
    }
    let Some((out_dir, shard_doc)) = shard::target(
        &req.out,
        plan.as_ref(),
        &splits,
        (req.identity)(&source),
        SPEC.manifest,
        req.force,
    ) else {
        return Ok(false);
    };
    let mut out = Output::begin(&out_dir, SPEC, req.force)?;
    // --force replaces what this run writes; an earlier run's other targets stay.
    let targets: Vec<&str> = sinks
        .iter()
        .map(|s| s.target())
        .chain(["problems.json"])
        .collect();
    out.replace_only(&targets);
    let mut written: Vec<Written> = Vec::new();
    let mut counts = Map::new();
    for (k, s) in splits.iter().enumerate() {
        counts.insert(
            s.name.clone(),
            json!({"frames": s.frame_count(), "episodes": s.episodes.len(),
                   "annotations": s.lang_folder(&req.lang_folder).map_or(0, |l| l.annotations.len())}),
        );
        // This run's frames of the split: whole episodes, or the shard's pieces of them.
        let feed = SplitFeed {
            split: s,
            pieces: shard::pieces(plan.as_ref(), k, s),
            quiet: req.quiet,
            source: &source,
            shard: plan.as_ref().map(|p| p.shard),
        };
        for sink in sinks.iter_mut() {
            written.extend(sink.split(&feed, &out)?);
        }
    }
    for sink in sinks.iter_mut() {
        written.extend(sink.finish(&splits, &out)?);
    }
    if req.skip_bad {
        written.push(super::write_problems(
            &out.dir().join("problems.json"),
            &problems,
        )?);
    }

    let rel = |w: &Written| json!({"path": out.rel(Path::new(&w.path)), "rows": w.rows, "bytes": w.bytes});
    let source_format = match splits.first().map(|s| &s.store) {
        Some(FrameStore::Mcap(_)) => "calvin-tool-mcap",
        Some(FrameStore::Parquet(_)) => "calvin-tool-parquet",
        _ => "calvin-npz",
    };
    let mut manifest = json!({
        "tool": "calvin-tool",
        "version": env!("CARGO_PKG_VERSION"),
        "source": source,
        "source_format": source_format,
        "splits": splits.iter().map(|s| s.name.as_str()).collect::<Vec<_>>(),
        "counts": counts,
    });
    let m = manifest.as_object_mut().expect("object");
    m.extend(req.options.clone());
    m.insert("skip_bad".into(), json!(req.skip_bad));
    m.insert("problems".into(), json!(problems));
    m.insert("conventions".into(), conventions());
    m.insert(
        "files".into(),
        json!(written.iter().map(rel).collect::<Vec<_>>()),
    );
    for (key, section) in sinks.iter().filter_map(|s| s.manifest()) {
        m.insert(key.into(), section);
    }
    if let Some(doc) = shard_doc {
        m.insert("shard".into(), doc);
    }
    out.write_manifest(SPEC.manifest, manifest)?;
    out.commit()?;
    let frames: u64 = match &plan {
        Some(p) => p.range().1 - p.range().0,
        None => splits.iter().map(|s| s.frame_count()).sum(),
    };
    if !req.quiet {
        crate::note!(
            "wrote {} files for {frames} frames from {} to {}",
            written.len() + 1,
            ds.root.display(),
            out_dir.display()
        );
    }
    super::report_skipped(&problems, &req.out.join("problems.json"));
    Ok(true)
}
