//! Running totals of a split: per-feature stats summaries and the episode rows.

use rayon::prelude::*;
use serde_json::{json, Value};

use crate::error::{Error, Result};

use super::*;

/// What one episode contributes to the episodes table.
pub(super) struct EpisodeRow {
    pub(super) length: u64,
    pub(super) tasks: Vec<String>,
    pub(super) data: At,
    pub(super) from: u64,
    pub(super) videos: Vec<(At, f64)>,
    pub(super) recording: usize,
    pub(super) scene: &'static str,
    pub(super) first_frame: u64,
    pub(super) last_frame: u64,
    pub(super) annotation: Option<usize>,
    /// Per feature, this episode's statistics.
    pub(super) stats: Vec<stats::Flat>,
}

/// `stat -> per-dimension values`, in [`stats::STATS`] order.
pub(super) type Summary = Vec<(&'static str, Vec<f64>)>;

/// A feature's summary from its columns' statistics (first at `at`), or its camera's histograms.
pub(super) fn feature_summary(f: &Feature, cols: &[stats::Stats], img: &[stats::Image]) -> Summary {
    match f.kind {
        Kind::Video(c) => img[c].summary(),
        _ => stats::summary(cols),
    }
}

/// The statistics of every column in the dataset, built an episode at a time: the exact sums
/// and the values as a multiset (bounded by the distinct values, not the rows).
pub(super) struct Totals {
    pub(super) columns: Vec<(crate::derive::stats::Partial, stats::Multiset)>,
    /// The `index` column: 0..N-1 by construction, so its quantiles need no values kept (it
    /// is the one column whose values never repeat, one per output row).
    pub(super) index: usize,
}

impl Totals {
    pub(super) fn new(feats: &[Feature]) -> Totals {
        let mut at = 0;
        let mut index = usize::MAX;
        for f in feats {
            if f.name == "index" {
                index = at;
            }
            at += width(f);
        }
        Totals {
            columns: (0..at).map(|_| Default::default()).collect(),
            index,
        }
    }

    /// One finished episode: its values per column (left sorted), to its own statistics and
    /// into the totals; returns its features' summaries.
    pub(super) fn episode(
        &mut self,
        feats: &[Feature],
        values: &mut [Vec<f64>],
        img: &[stats::Image],
    ) -> Vec<stats::Flat> {
        let index = self.index;
        let one = |(k, (col, (all, set))): (usize, (&mut Vec<f64>, &mut (_, stats::Multiset)))| {
            let (p, st) = stats::of_slice(col);
            crate::derive::stats::Partial::merge(all, &p);
            if k != index {
                set.extend(col);
            }
            col.clear();
            st
        };
        // Parallel over columns only where an episode is long enough to pay for it.
        let per: Vec<stats::Stats> = if values.first().map_or(0, Vec::len) > 4096 {
            values
                .par_iter_mut()
                .zip(self.columns.par_iter_mut())
                .enumerate()
                .map(one)
                .collect()
        } else {
            values
                .iter_mut()
                .zip(self.columns.iter_mut())
                .enumerate()
                .map(one)
                .collect()
        };
        summaries(feats, &per, img)
            .iter()
            .map(|s| stats::Flat::new(s))
            .collect()
    }

    /// A shard's totals for the merge: per column its exact sums and how many (value, count)
    /// runs follow in the values file; the runs of every column in order.
    pub(super) fn shard_record(&mut self) -> (Vec<Value>, Vec<(f64, u64)>) {
        let mut all = Vec::new();
        let cols = self
            .columns
            .iter_mut()
            .map(|(p, set)| {
                let runs = set.runs();
                let n = runs.len();
                all.extend(runs);
                json!({"partial": p.to_json(), "runs": n})
            })
            .collect();
        (cols, all)
    }

    /// Shards' totals joined: sums merged exactly, values as one multiset.
    pub(super) fn absorb_shard(&mut self, cols: &[Value], runs: &[(f64, u64)]) -> Result<()> {
        if cols.len() != self.columns.len() {
            return Err(Error::msg(format!(
                "a shard has statistics of {} columns, this dataset has {}",
                cols.len(),
                self.columns.len()
            )));
        }
        let mut at = 0usize;
        for ((p, set), c) in self.columns.iter_mut().zip(cols) {
            // (an empty shard's min and max are infinite: null in JSON)
            if c["partial"]["count"].as_u64() != Some(0) {
                let q = crate::derive::stats::Partial::from_json(&c["partial"])
                    .ok_or_else(|| Error::msg("a shard's column statistics are not readable"))?;
                crate::derive::stats::Partial::merge(p, &q);
            }
            let n = c["runs"].as_u64().unwrap_or(0) as usize;
            let part = runs
                .get(at..at + n)
                .ok_or_else(|| Error::msg("a shard's values file is shorter than its record"))?;
            set.absorb_runs(part);
            at += n;
        }
        Ok(())
    }

    /// The dataset's summary per feature.
    pub(super) fn finish(mut self, feats: &[Feature], img: &[stats::Image]) -> Vec<Summary> {
        let cols: Vec<stats::Stats> = self
            .columns
            .par_iter_mut()
            .enumerate()
            .map(|(k, (p, set))| {
                if k == self.index {
                    // numpy's sorted 0..N-1, position i holding i
                    stats::of_positions(p, &|i| i as f64)
                } else {
                    stats::of_multiset(p, set)
                }
            })
            .collect();
        summaries(feats, &cols, img)
    }
}

/// Each feature's summary from the statistics of all columns (features' columns in order).
pub(super) fn summaries(
    feats: &[Feature],
    cols: &[stats::Stats],
    img: &[stats::Image],
) -> Vec<Summary> {
    let mut at = 0;
    feats
        .iter()
        .map(|f| {
            let s = feature_summary(f, &cols[at..at + width(f)], img);
            at += width(f);
            s
        })
        .collect()
}
