//! `--skip-bad`: frames that are missing or do not decode are left out, reported, and each
//! recording is cut around them, so that nothing downstream (scene diffs, windows, MCAP files)
//! spans a gap.
//!
//! A check pass reads every frame's members that the command needs (in parallel) before the
//! run; it doubles the reading, which is the price of a damaged download and paid only with the
//! flag. An episode cut by bad frames becomes one episode per run of good frames (indices are
//! renumbered in start order); an annotation that covers a bad frame, or no longer lies inside
//! one episode, is dropped and reported. For our MCAP and Parquet sources an episode that does
//! not read back is dropped whole.

use rayon::prelude::*;
use serde::Serialize;

use super::calvin::npz::{self, Key};
use super::{Dataset, FrameStore, Split};
use crate::error::Result;
use crate::model::Episode;
use crate::progress;

/// Something `--skip-bad` left out (`problems.json`, and the manifest).
#[derive(Debug, Clone, Serialize)]
pub struct Problem {
    pub split: String,
    /// "frames", "episode" (frames left out), "annotation", "archive" or "side file" (none)
    pub kind: &'static str,
    pub file: String,
    pub first_frame: u64,
    /// Inclusive.
    pub last_frame: u64,
    pub reason: String,
}

fn check_frame(s: &Split, dir: &std::path::Path, frame: u64, keys: &[Key]) -> Result<()> {
    if let super::calvin::Tree::Stream(_) = s.tree {
        // Parsed (state only) as it arrived; `convert` refused other keys before.
        return s.tree.read_frame(dir, frame).map(|_| ());
    }
    let mut z = s.tree.npz(dir, frame)?;
    for &k in keys {
        z.check_key(k)?;
    }
    Ok(())
}

/// Check every frame, cut the episodes, drop the annotations that lost their frames.
pub fn cut_bad(ds: &mut Dataset, keys: &[Key], quiet: bool) -> Result<Vec<Problem>> {
    let mut problems = Vec::new();
    // A truncated archive: where it ends, and what it lacks (side files, a split's scene).
    if let Some(t) = ds.splits.first().and_then(|s| s.tree.truncation()) {
        let file = match &ds.splits[0].tree {
            super::calvin::Tree::Zip(z) => z.path.display().to_string(),
            _ => "<stdin>".to_string(),
        };
        problems.push(Problem {
            split: String::new(),
            kind: "archive",
            file,
            first_frame: 0,
            last_frame: 0,
            reason: format!("truncated: {}", t.detail),
        });
    }
    for s in &ds.splits {
        for e in &s.incomplete {
            problems.push(Problem {
                split: s.name.clone(),
                kind: "side file",
                file: e
                    .path
                    .as_ref()
                    .map_or(String::new(), |p| p.display().to_string()),
                first_frame: 0,
                last_frame: 0,
                reason: e.detail.clone(),
            });
        }
    }
    // A split none of whose recordings has a scene is left out (said above).
    let (kept, left): (Vec<Split>, Vec<Split>) = std::mem::take(&mut ds.splits)
        .into_iter()
        .partition(|s| !s.episodes.is_empty() || s.incomplete.is_empty());
    ds.splits = kept;
    if ds.splits.is_empty() {
        let why: Vec<String> = left
            .iter()
            .flat_map(|s| s.incomplete.iter().map(|e| e.to_string()))
            .collect();
        return Err(crate::error::Error::new(
            &ds.root,
            format!("no split is left to read: {}", why.join("; ")),
        ));
    }
    for s in &mut ds.splits {
        let bad = match &s.store {
            FrameStore::Npz(dir) => npz_bad_frames(s, dir, keys, quiet, &mut problems)?,
            _ => source_bad_episodes(s, &mut problems)?,
        };
        if bad.is_empty() {
            continue;
        }
        recut(s, &bad, &mut problems);
    }
    Ok(problems)
}

/// Inclusive id ranges of bad frames (missing or undecodable), sorted.
fn npz_bad_frames(
    s: &Split,
    dir: &std::path::Path,
    keys: &[Key],
    quiet: bool,
    problems: &mut Vec<Problem>,
) -> Result<Vec<(u64, u64)>> {
    let mut bad: Vec<(u64, u64)> = s.missing.clone();
    for (e, &(a, b)) in s.missing_errors().iter().zip(&s.missing) {
        problems.push(Problem {
            split: s.name.clone(),
            kind: "frames",
            file: npz::frame_file(dir, a).display().to_string(),
            first_frame: a,
            last_frame: b,
            reason: e.detail.clone(),
        });
    }
    let ids = s.present_frames();
    let pb = progress::bar(ids.len() as u64, &format!("{} check", s.name), quiet);
    let mut failed: Vec<(u64, String)> = ids
        .par_iter()
        .filter_map(|&f| {
            let r = check_frame(s, dir, f, keys);
            pb.inc(1);
            r.err().map(|e| (f, e.detail))
        })
        .collect();
    pb.finish_and_clear();
    crate::cancel::check()?;
    failed.sort();
    for (f, reason) in failed {
        bad.push((f, f));
        let file = npz::frame_file(dir, f).display().to_string();
        problems.push(Problem {
            split: s.name.clone(),
            kind: "frames",
            file,
            first_frame: f,
            last_frame: f,
            reason,
        });
    }
    bad.sort();
    Ok(bad)
}

/// MCAP / Parquet sources: an episode that fails to read back is dropped whole.
fn source_bad_episodes(s: &Split, problems: &mut Vec<Problem>) -> Result<Vec<(u64, u64)>> {
    let mut bad = Vec::new();
    for ep in &s.episodes {
        if let Err(e) = s.for_each_chunk(ep, |_| Ok(())) {
            crate::cancel::check()?;
            bad.push((ep.start, ep.end));
            problems.push(Problem {
                split: s.name.clone(),
                kind: "episode",
                file: e
                    .path
                    .as_ref()
                    .map_or(String::new(), |p| p.display().to_string()),
                first_frame: ep.start,
                last_frame: ep.end,
                reason: e.detail,
            });
        }
    }
    Ok(bad)
}

/// Replace the episodes by their runs of good frames and re-home the annotations.
fn recut(s: &mut Split, bad: &[(u64, u64)], problems: &mut Vec<Problem>) {
    let old = std::mem::take(&mut s.episodes);
    // Only MCAP stores are indexed by episode: keep their slice lists in step.
    let old_mcap = match &mut s.store {
        FrameStore::Mcap(v) => Some(std::mem::take(v)),
        _ => None,
    };
    let mut new_mcap = Vec::new();
    for ep in &old {
        let mut next = ep.start;
        let lo = bad.partition_point(|&(_, b)| b < ep.start);
        let mut runs = Vec::new();
        for &(a, b) in bad[lo..].iter().take_while(|&&(a, _)| a <= ep.end) {
            if a > next {
                runs.push((next, a - 1));
            }
            next = next.max(b.saturating_add(1));
        }
        if next <= ep.end {
            runs.push((next, ep.end));
        }
        for (start, end) in runs {
            if let Some(m) = &old_mcap {
                new_mcap.push(m.get(ep.index).cloned().unwrap_or_default());
            }
            s.episodes.push(Episode {
                split: ep.split.clone(),
                index: s.episodes.len(),
                scene: ep.scene,
                start,
                end,
            });
        }
    }
    if old_mcap.is_some() {
        s.store = FrameStore::Mcap(new_mcap);
    }
    s.missing.clear();
    let episodes = std::mem::take(&mut s.episodes);
    for l in &mut s.lang {
        let before = std::mem::take(&mut l.annotations);
        for mut a in before {
            let home = {
                let i = episodes.partition_point(|e| e.start <= a.start);
                episodes[..i]
                    .last()
                    .filter(|e| e.contains(a.start) && a.end >= 1 && a.end - 1 <= e.end)
                    .map(|e| e.index)
            };
            match home {
                Some(h) => {
                    a.episode = Some(h);
                    l.annotations.push(a);
                }
                None if a.episode.is_some() => problems.push(Problem {
                    split: s.name.clone(),
                    kind: "annotation",
                    file: s
                        .dir
                        .join(&l.name)
                        .join("auto_lang_ann.npy")
                        .display()
                        .to_string(),
                    first_frame: a.start,
                    last_frame: a.end.saturating_sub(1),
                    reason: format!(
                        "annotation {} ({}) dropped: its frames [{}, {}) include a bad frame",
                        a.index, a.task, a.start, a.end
                    ),
                }),
                None => l.annotations.push(a),
            }
        }
    }
    s.episodes = episodes;
}
