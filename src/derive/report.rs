//! What `calvin-tool report` shows, gathered in one pass over the state members of every split:
//! the exact column statistics of `stats` (same [`Column`] code, so the page and stats.json carry
//! the same numbers), numpy-equal histograms of RO, SO and relative actions, the annotation
//! coverage along each split's frame ids, and top-view (x-y) tracks of the TCP and the blocks per
//! scene, subsampled to a fixed point budget. Memory: the values of one split's 46 columns (8
//! bytes each, as `stats`), dropped before the next split.

use rayon::prelude::*;
use serde_json::Value;

use crate::derive::stats::Column;
use crate::error::Result;
use crate::model::{Annotation, BlockOrder, Frame, Scene, COLOURS};
use crate::schema::{self, Field};
use crate::source::Split;

/// The columns a report describes: RO, SO by colour, relative actions (names as in stats.json).
pub fn fields() -> Vec<(&'static str, Field)> {
    let mut v: Vec<(&'static str, Field)> = Vec::new();
    v.extend(schema::ro().into_iter().map(|f| ("RO", f)));
    v.extend(
        schema::so(BlockOrder::Colour)
            .into_iter()
            .map(|f| ("SO", f)),
    );
    v.extend(
        schema::rel_action()
            .into_iter()
            .map(|f| ("relative actions", f)),
    );
    v
}

/// The values of [`fields`] for one frame.
fn row(f: &Frame, scene: Scene) -> [f64; 46] {
    let mut r = [0.0; 46];
    r[..15].copy_from_slice(&f.robot_obs);
    r[15..39].copy_from_slice(&f.so(scene, BlockOrder::Colour));
    r[39..].copy_from_slice(&f.rel_actions);
    r
}

/// `np.histogram(values, bins)` counts and edges, computed the way numpy does for equal bins
/// (edges from `linspace`, then its index corrections), so the page's counts equal numpy's.
#[derive(Debug, Clone, PartialEq)]
pub struct Histogram {
    pub edges: Vec<f64>,
    pub counts: Vec<u64>,
}

impl Histogram {
    /// From values sorted in total order (NaN and infinities, at the ends, are left out: they
    /// fall in no bin).
    pub fn of_sorted(sorted: &[f64], bins: usize) -> Histogram {
        let first = sorted.iter().position(|x| x.is_finite());
        let last = sorted.iter().rposition(|x| x.is_finite());
        let finite = match (first, last) {
            (Some(a), Some(b)) => &sorted[a..=b],
            _ => &[][..],
        };
        let bins = bins.max(1);
        let (mut lo, mut hi) = match (finite.first(), finite.last()) {
            (Some(&a), Some(&b)) => (a, b),
            _ => (0.0, 1.0),
        };
        if lo == hi {
            // numpy widens an empty range by half a unit either side
            lo -= 0.5;
            hi += 0.5;
        }
        // np.linspace(lo, hi, bins + 1): i * step + lo, the last edge exactly hi
        let step = (hi - lo) / bins as f64;
        let mut edges: Vec<f64> = (0..=bins).map(|i| i as f64 * step + lo).collect();
        edges[bins] = hi;
        let norm = bins as f64 / (hi - lo);
        let mut counts = vec![0u64; bins];
        for &x in finite {
            let mut i = (((x - lo) * norm) as usize).min(bins);
            if i == bins {
                i -= 1;
            }
            if x < edges[i] {
                i -= 1;
            } else if i != bins - 1 && x >= edges[i + 1] {
                i += 1;
            }
            counts[i] += 1;
        }
        Histogram { edges, counts }
    }
}

/// One column of one split: its stats.json summary and its histogram.
pub struct ColumnReport {
    pub group: &'static str,
    pub field: Field,
    pub summary: Value,
    pub hist: Histogram,
}

/// One split's column reports.
pub struct SplitReport {
    pub name: String,
    pub frames: u64,
    pub columns: Vec<ColumnReport>,
}

/// Points (x, y) in order.
pub type Line = Vec<(f64, f64)>;

/// Top-view tracks of one scene: per series (TCP, then the blocks by colour), one polyline of
/// (x, y) per recording, every `stride`-th frame of the scene.
pub struct Tracks {
    pub scene: Scene,
    pub frames: u64,
    pub stride: u64,
    pub series: Vec<(String, Vec<Line>)>,
}

impl Tracks {
    fn new(scene: Scene, frames: u64, points: usize) -> Tracks {
        let mut series = vec![("TCP".to_string(), Vec::new())];
        series.extend(COLOURS.iter().map(|c| (format!("{c} block"), Vec::new())));
        Tracks {
            scene,
            frames,
            stride: frames.div_ceil(points.max(1) as u64).max(1),
            series,
        }
    }
}

/// What a report needs from the frames.
pub struct Gathered {
    pub splits: Vec<SplitReport>,
    pub tracks: Vec<Tracks>,
    /// Frames whose state appears in two splits (derive/defects.rs).
    pub duplicates: Vec<super::defects::Duplicate>,
}

/// Streams every split once: statistics and histograms per split, tracks per scene.
pub fn gather(
    splits: &[&Split],
    bins: usize,
    points: usize,
    mut progress: impl FnMut(u64),
) -> Result<Gathered> {
    let fields = fields();
    let mut tracks: Vec<Tracks> = Vec::new();
    for sc in Scene::ALL {
        let n: u64 = splits
            .iter()
            .flat_map(|s| s.episodes.iter())
            .filter(|e| e.scene == sc)
            .map(|e| e.len())
            .sum();
        if n > 0 {
            tracks.push(Tracks::new(sc, n, points));
        }
    }
    // a frame's position among its scene's frames, for the subsampling
    let mut seen = vec![0u64; tracks.len()];
    let mut out = Vec::new();
    let mut keys = super::defects::StateKeys::default();
    for s in splits {
        let mut cols: Vec<Column> = (0..fields.len()).map(|_| Column::default()).collect();
        for ep in &s.episodes {
            let t = tracks
                .iter()
                .position(|t| t.scene == ep.scene)
                .expect("scene");
            tracks[t]
                .series
                .iter_mut()
                .for_each(|(_, l)| l.push(Vec::new()));
            s.for_each_chunk(ep, |chunk| {
                let rows: Vec<[f64; 46]> = chunk.par_iter().map(|f| row(f, ep.scene)).collect();
                let k: Vec<(u64, u64)> = chunk
                    .par_iter()
                    .map(|f| (f.frame, super::defects::state_key(f)))
                    .collect();
                keys.add(&s.name, k);
                cols.par_iter_mut().enumerate().for_each(|(j, c)| {
                    rows.iter().for_each(|r| c.add(r[j]));
                });
                let tr = &mut tracks[t];
                for r in &rows {
                    if seen[t].is_multiple_of(tr.stride) {
                        let so = &r[15..39];
                        tr.series[0].1.last_mut().unwrap().push((r[0], r[1]));
                        for b in 0..COLOURS.len() {
                            let xy = (so[6 + 6 * b], so[7 + 6 * b]);
                            tr.series[1 + b].1.last_mut().unwrap().push(xy);
                        }
                    }
                    seen[t] += 1;
                }
                progress(chunk.len() as u64);
                Ok(())
            })?;
        }
        let columns = cols
            .par_iter_mut()
            .zip(fields.par_iter())
            .map(|(c, (group, field))| {
                let summary = c.summary(); // sorts the values
                ColumnReport {
                    group,
                    field: field.clone(),
                    summary,
                    hist: Histogram::of_sorted(&c.values, bins),
                }
            })
            .collect();
        out.push(SplitReport {
            name: s.name.clone(),
            frames: s.frame_count(),
            columns,
        });
    }
    for t in &mut tracks {
        t.series
            .iter_mut()
            .for_each(|(_, l)| l.retain(|p| !p.is_empty()));
    }
    Ok(Gathered {
        splits: out,
        tracks,
        duplicates: keys.duplicates(),
    })
}

/// For `bins` equal spans of frame ids `lo..=hi`: the most annotation windows covering any one
/// frame of the span (windows are CALVIN's `[start, end)`).
pub fn coverage(annotations: &[Annotation], lo: u64, hi: u64, bins: usize) -> Vec<u32> {
    let bins = bins.max(1);
    let span = (hi.saturating_sub(lo) + 1) as f64;
    let bin_of =
        |f: u64| (((f.clamp(lo, hi) - lo) as f64 / span * bins as f64) as usize).min(bins - 1);
    let mut events: Vec<(u64, i64)> = Vec::with_capacity(2 * annotations.len());
    for a in annotations.iter().filter(|a| a.end > a.start) {
        events.push((a.start, 1));
        events.push((a.end, -1)); // end is exclusive: the count drops at `end`
    }
    events.sort_unstable();
    let mut out = vec![0u32; bins];
    let mut level: i64 = 0;
    let mut i = 0;
    while i < events.len() {
        let at = events[i].0;
        while i < events.len() && events[i].0 == at {
            level += events[i].1;
            i += 1;
        }
        // frames at..next-1 have `level` windows over them
        let next = events.get(i).map_or(at, |e| e.0);
        if level > 0 && next > at && at <= hi && next > lo {
            for b in &mut out[bin_of(at)..=bin_of(next - 1)] {
                *b = (*b).max(level as u32);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_puts_edges_where_numpy_does() {
        // np.histogram([0, 1, 1, 2, 3, 10], bins=5) -> [3, 2, 0, 0, 1] with edges 0, 2, ..., 10
        let h = Histogram::of_sorted(&[0.0, 1.0, 1.0, 2.0, 3.0, 10.0], 5);
        assert_eq!(h.counts, vec![3, 2, 0, 0, 1]);
        assert_eq!(h.edges, vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        // a constant column: numpy's range is (x - 0.5, x + 0.5), everything in the middle bin
        let h = Histogram::of_sorted(&[2.0, 2.0], 3);
        assert_eq!(h.counts, vec![0, 2, 0]);
        assert_eq!(h.edges[0], 1.5);
    }

    fn ann(start: u64, end: u64) -> Annotation {
        Annotation {
            split: "training".into(),
            lang_folder: "lang_annotations".into(),
            index: 0,
            task: "open_drawer".into(),
            task_id: Some(14),
            instruction: String::new(),
            start,
            end,
            episode: None,
            embedding: None,
        }
    }

    #[test]
    fn coverage_counts_overlapping_windows_and_excludes_the_end() {
        // frames 0..=99 in 10 bins of 10 frames
        let c = coverage(&[ann(0, 30), ann(20, 40), ann(90, 91)], 0, 99, 10);
        assert_eq!(c, vec![1, 1, 2, 1, 0, 0, 0, 0, 0, 1]);
        // [0, 30) ends before frame 30: a window [30, 31) alone covers bin 3
        let c = coverage(&[ann(0, 30), ann(30, 31)], 0, 99, 10);
        assert_eq!(c[2..4], [1, 1]);
    }
}
