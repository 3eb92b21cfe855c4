//! Shards: one run's frames cut into N disjoint, contiguous ranges of about equal frame count.
//!
//! The frames of the selected splits are laid end to end (splits in order, episodes by start,
//! frames in order): position 0..total. Shard `i` of `n` owns the positions `[bounds[i],
//! bounds[i + 1])`. Cuts fall where the output allows ([`Cuts`]): anywhere for Parquet, stats and
//! windows, only at file boundaries for MCAP. Window ownership follows from the frame ranges:
//! a labeled window belongs to the shard holding its last frame, an unlabeled one to the shard
//! holding its first, so each window is written exactly once (docs/cluster.md).

use std::path::{Path, PathBuf};

use serde_json::{json, Value};

use crate::error::{Error, Result};
use crate::model::Episode;
use crate::source::Split;

pub use crate::model::Shard;

/// Where a shard writes: `OUT/shard-0003-of-0016`.
pub fn dir_name(index: usize, count: usize) -> String {
    format!("shard-{index:04}-of-{count:04}")
}

/// `shard-IIII-of-NNNN` back to `(I, N)`.
pub fn parse_dir_name(name: &str) -> Option<(usize, usize)> {
    let rest = name.strip_prefix("shard-")?;
    let (i, n) = rest.split_once("-of-")?;
    let (i, n) = (i.parse().ok()?, n.parse().ok()?);
    (i < n).then_some((i, n))
}

/// Help text of `--num-shards` (one text for every command).
pub const NUM_SHARDS_HELP: &str = "Cut the run into N shards of about equal frame count and run one of them (--shard-index); each writes a complete output to OUT/shard-IIII-of-NNNN/, which `calvin-tool merge` joins into exactly the single run's output. Without the flags, a Slurm array task takes them from SLURM_ARRAY_TASK_ID (minus SLURM_ARRAY_TASK_MIN) and SLURM_ARRAY_TASK_COUNT; --num-shards 1 forces a single run";

/// The shard of this run: from the flags, else from a Slurm array task's environment, else none
/// (a single run). `--num-shards 1` alone is a single run whatever the environment says.
/// `--skip-bad` is refused with shards: it recuts recordings by what the whole dataset holds.
pub fn from_args(
    num: Option<usize>,
    index: Option<usize>,
    skip_bad: bool,
) -> Result<Option<Shard>> {
    let shard = parse_args(num, index)?;
    if shard.is_some() && skip_bad {
        return Err(Error::msg(
            "--skip-bad cuts recordings by what the whole dataset holds and cannot be sharded: run `calvin-tool validate` first, or run without shards",
        ));
    }
    Ok(shard)
}

fn parse_args(num: Option<usize>, index: Option<usize>) -> Result<Option<Shard>> {
    let env = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
    let (count, index, from) = match (num, index) {
        (Some(n), Some(i)) => (n, i, "--shard-index"),
        (Some(1), None) => return Ok(None),
        (Some(_), None) => {
            return Err(Error::msg(
                "--num-shards needs --shard-index (or run it as a Slurm array task)",
            ))
        }
        (None, Some(_)) => return Err(Error::msg("--shard-index needs --num-shards")),
        (None, None) => match (env("SLURM_ARRAY_TASK_ID"), env("SLURM_ARRAY_TASK_COUNT")) {
            (Some(id), Some(count)) => {
                let parse = |k: &str, v: &str| {
                    v.parse::<usize>()
                        .map_err(|_| Error::msg(format!("{k}={v:?} is not a whole number")))
                };
                let id = parse("SLURM_ARRAY_TASK_ID", &id)?;
                let min = match env("SLURM_ARRAY_TASK_MIN") {
                    Some(m) => parse("SLURM_ARRAY_TASK_MIN", &m)?,
                    None => 0,
                };
                let count = parse("SLURM_ARRAY_TASK_COUNT", &count)?;
                let index = id.checked_sub(min).ok_or_else(|| {
                    Error::msg("SLURM_ARRAY_TASK_ID is below SLURM_ARRAY_TASK_MIN")
                })?;
                (count, index, "SLURM_ARRAY_TASK_ID - SLURM_ARRAY_TASK_MIN")
            }
            _ => return Ok(None),
        },
    };
    if count == 0 {
        return Err(Error::msg("--num-shards must be 1 or more"));
    }
    if index >= count {
        return Err(Error::msg(format!(
            "shard index {index} (from {from}) is not below the shard count {count}: use --array=0-{} with --num-shards {count}, or an array without steps",
            count - 1
        )));
    }
    // `--num-shards 1 --shard-index 0` (or an array of one task) is a run of one shard: it
    // writes OUT/shard-0000-of-0001, which merge turns into the single run's output.
    Ok(Some(Shard { index, count }))
}

/// Where a shard may end.
pub enum Cuts {
    /// Between any two frames (Parquet, windows, stats).
    Anywhere,
    /// Only at these positions (MCAP: the first frame of each file), sorted.
    At(Vec<u64>),
}

pub use crate::model::Piece;

/// The layout of frames and the shard boundaries.
#[derive(Debug, Clone)]
pub struct Plan {
    /// Position of each split's first frame (and the total at the end).
    split_offsets: Vec<u64>,
    /// Per split, the position of each episode's first frame relative to its split.
    ep_offsets: Vec<Vec<u64>>,
    /// `count + 1` positions; shard `i` is `[bounds[i], bounds[i+1])`.
    pub bounds: Vec<u64>,
    pub shard: Shard,
}

impl Plan {
    pub fn new(splits: &[&Split], shard: Shard, cuts: &Cuts) -> Plan {
        let mut split_offsets = vec![0u64];
        let mut ep_offsets = Vec::new();
        for s in splits {
            let mut off = Vec::with_capacity(s.episodes.len());
            let mut n = 0u64;
            for e in &s.episodes {
                off.push(n);
                n += e.len();
            }
            ep_offsets.push(off);
            split_offsets.push(split_offsets.last().unwrap() + n);
        }
        let total = *split_offsets.last().unwrap();
        let n = shard.count as u64;
        let mut bounds = vec![0u64];
        for k in 1..n {
            // u128: k * total never overflows
            let target = ((k as u128 * total as u128) / n as u128) as u64;
            let cut = match cuts {
                Cuts::Anywhere => target,
                Cuts::At(at) => nearest(at, target).unwrap_or(total),
            };
            let prev = *bounds.last().unwrap();
            bounds.push(cut.clamp(prev, total));
        }
        bounds.push(total);
        Plan {
            split_offsets,
            ep_offsets,
            bounds,
            shard,
        }
    }

    pub fn total(&self) -> u64 {
        *self.split_offsets.last().unwrap()
    }

    /// This shard's positions `[lo, hi)`.
    pub fn range(&self) -> (u64, u64) {
        let i = self.shard.index;
        (self.bounds[i], self.bounds[i + 1])
    }

    /// Position of a frame of an episode of split `split`.
    pub fn position(&self, split: usize, ep: &Episode, frame: u64) -> u64 {
        self.split_offsets[split] + self.ep_offsets[split][ep.index] + (frame - ep.start)
    }

    /// Whether this shard owns `frame` of `ep`.
    pub fn owns(&self, split: usize, ep: &Episode, frame: u64) -> bool {
        let (lo, hi) = self.range();
        let p = self.position(split, ep, frame);
        lo <= p && p < hi
    }

    /// This shard's frames of split `split`, as episode pieces in order.
    pub fn pieces(&self, split: usize, s: &Split) -> Vec<Piece> {
        let (lo, hi) = self.range();
        let mut out = Vec::new();
        for e in &s.episodes {
            let a = self.position(split, e, e.start);
            let b = a + e.len(); // exclusive
            let (x, y) = (a.max(lo), b.min(hi));
            if x < y {
                out.push(Piece {
                    split,
                    episode: e.index,
                    first: e.start + (x - a),
                    last: e.start + (y - a) - 1,
                });
            }
        }
        out
    }

    /// What a shard manifest records (and `merge` checks): the shard, its boundaries, its
    /// frame ranges per split, and the run (`run`: the command's options, plus the splits' sizes).
    pub fn describe(&self, splits: &[&Split], mut run: Value) -> Value {
        run["splits"] = splits
            .iter()
            .map(|s| json!({"name": s.name, "frames": s.frame_count(), "episodes": s.episodes.len()}))
            .collect();
        let (lo, hi) = self.range();
        let ranges: Vec<Value> = splits
            .iter()
            .enumerate()
            .flat_map(|(k, s)| {
                self.pieces(k, s).into_iter().map(move |p| {
                    json!({"split": s.name, "episode": p.episode, "first_frame": p.first, "last_frame": p.last})
                })
            })
            .collect();
        let fingerprints: serde_json::Map<String, Value> = splits
            .iter()
            .enumerate()
            .map(|(k, s)| {
                let r: Vec<(u64, u64)> = self
                    .pieces(k, s)
                    .iter()
                    .map(|p| (p.first, p.last))
                    .collect();
                (s.name.clone(), Value::String(s.fingerprint(&r)))
            })
            .collect();
        json!({
            "index": self.shard.index,
            "fingerprints": fingerprints,
            "count": self.shard.count,
            "bounds": self.bounds,
            "positions": [lo, hi],
            "frames": hi - lo,
            "total_frames": self.total(),
            "ranges": ranges,
            "run": run,
        })
    }
}

/// This run's frames of split `k`: the shard's pieces, or every episode whole.
pub fn pieces(plan: Option<&Plan>, k: usize, s: &Split) -> Vec<Piece> {
    match plan {
        Some(p) => p.pieces(k, s),
        None => s
            .episodes
            .iter()
            .map(|e| Piece {
                split: k,
                episode: e.index,
                first: e.start,
                last: e.end,
            })
            .collect(),
    }
}

/// Where this run writes (OUT, or its shard folder) and the shard record for its manifest;
/// `None` when the shard is complete already and is skipped.
pub fn target(
    out: &Path,
    plan: Option<&Plan>,
    splits: &[&Split],
    run: Value,
    manifest: &str,
    force: bool,
) -> Option<(PathBuf, Option<Value>)> {
    let doc = plan.map(|p| p.describe(splits, run));
    let dir = out_dir(out, plan.map(|p| p.shard));
    match &doc {
        Some(d) if already_done(&dir, manifest, d, force) => None,
        _ => Some((dir, doc)),
    }
}

/// The allowed position closest to `target` (the lower one on a tie).
fn nearest(at: &[u64], target: u64) -> Option<u64> {
    let i = at.partition_point(|&p| p < target);
    let above = at.get(i).copied();
    let below = i.checked_sub(1).map(|j| at[j]);
    match (below, above) {
        (Some(b), Some(a)) => Some(if target - b <= a - target { b } else { a }),
        (b, a) => b.or(a),
    }
}

/// The output folder of this run: OUT itself, or OUT/shard-IIII-of-NNNN.
fn out_dir(out: &Path, shard: Option<Shard>) -> PathBuf {
    match shard {
        Some(s) => out.join(dir_name(s.index, s.count)),
        None => out.to_path_buf(),
    }
}

/// A shard rerun: if `dir`'s manifest says the same shard of the same run is complete, the
/// run is skipped (preempted array tasks are resubmitted whole). Returns whether to skip.
fn already_done(dir: &Path, manifest: &str, shard: &Value, force: bool) -> bool {
    if force {
        return false;
    }
    let Ok(text) = crate::fsx::read_input_text(&dir.join(manifest)) else {
        return false;
    };
    let Ok(doc) = serde_json::from_str::<Value>(&text) else {
        return false;
    };
    let same = doc.get("shard") == Some(shard);
    // Said even with --quiet: a job log should tell a skipped shard from a converted one.
    if same {
        crate::note!(
            "{} is complete (its {manifest} records this shard of the same run): skipped; --force redoes it",
            dir.display()
        );
    }
    same
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_cut_prefers_the_lower_on_ties() {
        assert_eq!(nearest(&[0, 10, 20], 15), Some(10));
        assert_eq!(nearest(&[0, 10, 20], 16), Some(20));
        assert_eq!(nearest(&[0, 10, 20], 25), Some(20));
        assert_eq!(nearest(&[], 5), None);
    }

    /// Every frame of every split in exactly one shard, in order; sizes within one frame of
    /// each other when cuts may fall anywhere, and only at allowed positions otherwise.
    #[test]
    fn shards_are_disjoint_cover_every_frame_and_balance() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/mini_D");
        let ds = crate::source::Dataset::open(&root, &Default::default()).unwrap();
        let splits: Vec<&Split> = ds.splits.iter().collect();
        let all: Vec<(usize, u64)> = splits
            .iter()
            .enumerate()
            .flat_map(|(k, s)| {
                s.episodes
                    .iter()
                    .flat_map(move |e| (e.start..=e.end).map(move |f| (k, f)))
            })
            .collect();
        assert_eq!(all.len(), 340);
        let allowed = vec![0, 70, 140, 200, 270];
        for n in 1..=9 {
            for cuts in [Cuts::Anywhere, Cuts::At(allowed.clone())] {
                let mut got = Vec::new();
                let mut sizes = Vec::new();
                for i in 0..n {
                    let plan = Plan::new(&splits, Shard { index: i, count: n }, &cuts);
                    let mut size = 0;
                    for (k, s) in splits.iter().enumerate() {
                        for p in plan.pieces(k, s) {
                            let ep = &s.episodes[p.episode];
                            assert!(ep.start <= p.first && p.first <= p.last && p.last <= ep.end);
                            for f in p.first..=p.last {
                                assert!(plan.owns(k, ep, f));
                                got.push((k, f));
                            }
                            size += p.last - p.first + 1;
                        }
                    }
                    assert_eq!(plan.range().1 - plan.range().0, size);
                    sizes.push(size);
                    if let Cuts::At(at) = &cuts {
                        assert!(
                            plan.bounds[1..n].iter().all(|b| at.contains(b)),
                            "{:?}",
                            plan.bounds
                        );
                    }
                }
                assert_eq!(got, all, "{n} shards");
                if matches!(cuts, Cuts::Anywhere) {
                    assert!(sizes.iter().max().unwrap() - sizes.iter().min().unwrap() <= 1);
                }
            }
        }
    }

    #[test]
    fn dir_names_round_trip() {
        assert_eq!(dir_name(3, 16), "shard-0003-of-0016");
        assert_eq!(parse_dir_name("shard-0003-of-0016"), Some((3, 16)));
        assert_eq!(parse_dir_name("shard-0016-of-0016"), None);
        assert_eq!(parse_dir_name("shards"), None);
    }
}
