//! LeRobot's statistics (`min, max, mean, std, count, q01..q99`), exact: of the values as stored
//! (float32 state widened to float64), population std, numpy's linear quantiles of every value.
//! Images per channel on value / 255, from 256-bin histograms (exact for uint8 pixels).
//!
//! The dataset's quantiles need every value of a column, so a column is kept as a [`Multiset`]:
//! each distinct value once, a repeated one as a (value, count) run. The annotations layout
//! repeats a frame in every window that covers it (40,000 windows over 70 frames are 2.56 M rows
//! of 70 distinct states), so its memory follows the distinct values, not the rows.

use serde_json::{json, Value};

use crate::derive::stats::{quantile, Partial, QUANTILES};

/// The stat names in the order LeRobot writes them.
pub const STATS: [&str; 10] = [
    "min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99",
];

/// One column's statistics: count, then min, max, mean, std, q01..q99 ([`STATS`] without count).
pub type Stats = (u64, [f64; 9]);

/// The statistics of `sorted` (ascending) whose exact sums are `p`.
pub fn of_sorted(p: &Partial, sorted: &[f64]) -> Stats {
    let mut v = [p.min, p.max, p.mean(), p.std(), 0.0, 0.0, 0.0, 0.0, 0.0];
    for (k, (_, q)) in QUANTILES.iter().enumerate() {
        v[4 + k] = quantile(sorted, *q);
    }
    (p.count, v)
}

/// The statistics of a slice, which is left sorted; and its exact sums (to merge).
pub fn of_slice(values: &mut [f64]) -> (Partial, Stats) {
    let mut p = Partial::default();
    for &x in values.iter() {
        p.add(x);
    }
    values.sort_unstable_by(f64::total_cmp);
    let st = of_sorted(&p, values);
    (p, st)
}

/// The values of one column for exact quantiles: sorted distinct values once (8 bytes each, as a
/// plain sorted column), values seen more than once as sorted (value, count) runs, and a
/// pending batch merged in when it grows. Values are equal when their bits are (total order).
#[derive(Debug, Default)]
pub struct Multiset {
    singles: Vec<f64>,
    runs: Vec<(f64, u64)>,
    pending: Vec<f64>,
}

/// Two ascending (value, count) streams as one, equal values summed.
fn merged(
    a: impl Iterator<Item = (f64, u64)>,
    b: impl Iterator<Item = (f64, u64)>,
) -> impl Iterator<Item = (f64, u64)> {
    let (mut a, mut b) = (a.peekable(), b.peekable());
    std::iter::from_fn(move || {
        let next = match (a.peek(), b.peek()) {
            (Some(x), Some(y)) => match x.0.total_cmp(&y.0) {
                std::cmp::Ordering::Less => a.next(),
                std::cmp::Ordering::Greater => b.next(),
                std::cmp::Ordering::Equal => {
                    let (x, y) = (a.next()?, b.next()?);
                    Some((x.0, x.1 + y.1))
                }
            },
            (Some(_), None) => a.next(),
            (None, _) => b.next(),
        };
        next
    })
}

impl Multiset {
    pub fn extend(&mut self, values: &[f64]) {
        self.pending.extend_from_slice(values);
        if self.pending.len() >= (1 << 16).max((self.singles.len() + self.runs.len()) / 2) {
            self.compact();
        }
    }

    fn compact(&mut self) {
        if self.pending.is_empty() {
            return;
        }
        let mut pending = std::mem::take(&mut self.pending);
        pending.sort_unstable_by(f64::total_cmp);
        let (singles, runs) = (
            std::mem::take(&mut self.singles),
            std::mem::take(&mut self.runs),
        );
        let old = merged(singles.into_iter().map(|x| (x, 1)), runs.into_iter());
        // pending as runs: ascending, equal neighbours grouped by the merge itself
        let new = pending.into_iter().map(|x| (x, 1));
        let mut group: Option<(f64, u64)> = None;
        for (x, c) in merged(old, new) {
            match &mut group {
                Some(g) if g.0.total_cmp(&x).is_eq() => g.1 += c,
                _ => {
                    if let Some(g) = group.replace((x, c)) {
                        self.push(g);
                    }
                }
            }
        }
        if let Some(g) = group {
            self.push(g);
        }
        self.singles.shrink_to_fit();
        self.runs.shrink_to_fit();
    }

    fn push(&mut self, (x, c): (f64, u64)) {
        if c == 1 {
            self.singles.push(x);
        } else {
            self.runs.push((x, c));
        }
    }

    /// Every value as ascending (value, count) runs.
    pub fn runs(&mut self) -> Vec<(f64, u64)> {
        self.compact();
        merged(
            self.singles.iter().map(|&x| (x, 1)),
            self.runs.iter().copied(),
        )
        .collect()
    }

    /// Another multiset's ascending runs joined in (a shard's, at a merge).
    pub fn absorb_runs(&mut self, other: &[(f64, u64)]) {
        self.compact();
        let (singles, runs) = (
            std::mem::take(&mut self.singles),
            std::mem::take(&mut self.runs),
        );
        let old = merged(singles.into_iter().map(|x| (x, 1)), runs.into_iter());
        let all: Vec<(f64, u64)> = merged(old, other.iter().copied()).collect();
        for r in all {
            self.push(r);
        }
    }

    pub fn count(&mut self) -> u64 {
        self.compact();
        self.singles.len() as u64 + self.runs.iter().map(|r| r.1).sum::<u64>()
    }

    /// numpy's linear quantiles at `qs` of every value added, in one walk of the sorted values.
    pub fn quantiles(&mut self, qs: &[f64]) -> Vec<f64> {
        let n = self.count();
        if n == 0 {
            return vec![f64::NAN; qs.len()];
        }
        // The sorted positions each quantile reads, and their values.
        let at: Vec<(u64, u64, f64)> = qs
            .iter()
            .map(|q| {
                let virt = q * (n - 1) as f64;
                let lo = virt.floor() as u64;
                (lo, (lo + 1).min(n - 1), virt - virt.floor())
            })
            .collect();
        let mut wanted: Vec<u64> = at.iter().flat_map(|a| [a.0, a.1]).collect();
        wanted.sort_unstable();
        wanted.dedup();
        let mut found = std::collections::HashMap::new();
        let mut seen = 0u64;
        let mut w = wanted.iter().peekable();
        let all = merged(
            self.singles.iter().map(|&x| (x, 1)),
            self.runs.iter().copied(),
        );
        for (x, c) in all {
            while let Some(&&i) = w.peek() {
                if i >= seen + c {
                    break;
                }
                found.insert(i, x);
                w.next();
            }
            seen += c;
            if w.peek().is_none() {
                break;
            }
        }
        at.iter()
            .map(|(lo, hi, t)| quantile(&[found[lo], found[hi]], *t))
            .collect()
    }
}

/// The statistics of `p.count` sorted values given by position (`at(i)` the i-th smallest).
pub fn of_positions(p: &Partial, at: &dyn Fn(u64) -> f64) -> Stats {
    let mut v = [p.min, p.max, p.mean(), p.std(), 0.0, 0.0, 0.0, 0.0, 0.0];
    let n = p.count;
    for (k, (_, q)) in QUANTILES.iter().enumerate() {
        v[4 + k] = if n == 0 {
            f64::NAN
        } else {
            let virt = q * (n - 1) as f64;
            let lo = virt.floor() as u64;
            quantile(&[at(lo), at((lo + 1).min(n - 1))], virt - virt.floor())
        };
    }
    (p.count, v)
}

/// The statistics of a column kept as a [`Multiset`] whose exact sums are `p`.
pub fn of_multiset(p: &Partial, m: &mut Multiset) -> Stats {
    let mut v = [p.min, p.max, p.mean(), p.std(), 0.0, 0.0, 0.0, 0.0, 0.0];
    let qs: Vec<f64> = QUANTILES.iter().map(|(_, q)| *q).collect();
    v[4..].copy_from_slice(&m.quantiles(&qs));
    (p.count, v)
}

/// A feature's summary in one allocation (an episode's row of the episodes table; 40,000
/// episodes are 40,000 of these): [`STATS`] order, count one value, the others one per dimension.
#[derive(Debug, Clone)]
pub struct Flat {
    dims: usize,
    values: Box<[f64]>,
}

impl Flat {
    pub fn new(summary: &[(&'static str, Vec<f64>)]) -> Flat {
        Flat {
            dims: summary.first().map_or(0, |s| s.1.len()),
            values: summary.iter().flat_map(|s| s.1.iter().copied()).collect(),
        }
    }

    /// The values of stat `si` ([`STATS`] index).
    pub fn get(&self, si: usize) -> &[f64] {
        let count = STATS.iter().position(|&s| s == "count").expect("count");
        let start = |k: usize| {
            if k <= count {
                k * self.dims
            } else {
                (k - 1) * self.dims + 1
            }
        };
        let len = if si == count { 1 } else { self.dims };
        &self.values[start(si)..start(si) + len]
    }
}

/// A feature's summary from the statistics of its columns (one per dimension).
pub fn summary(cols: &[Stats]) -> Vec<(&'static str, Vec<f64>)> {
    let mut out = Vec::with_capacity(STATS.len());
    let mut k = 0;
    for name in STATS {
        if name == "count" {
            out.push((name, vec![cols.first().map_or(0, |c| c.0) as f64]));
        } else {
            out.push((name, cols.iter().map(|c| c.1[k]).collect()));
            k += 1;
        }
    }
    out
}

/// Per-channel pixel histograms of one camera.
#[derive(Debug, Clone)]
pub struct Image {
    pub hist: [[u64; 256]; 3],
    pub frames: u64,
    /// A depth camera's: exact sums of its metres, and how often each 12-bit code is stored.
    pub depth: Option<Box<Depth>>,
}

/// A depth stream's statistics: min, max, mean and std of the npz's metres (exact), quantiles of
/// the stored codes' depths (exact for what is stored: within a code of the npz).
#[derive(Debug, Clone)]
pub struct Depth {
    pub partial: Partial,
    pub codes: Vec<u64>,
}

impl Default for Depth {
    fn default() -> Self {
        Depth {
            partial: Partial::default(),
            codes: vec![0; super::depth::QMAX as usize + 1],
        }
    }
}

impl Default for Image {
    fn default() -> Self {
        Image {
            hist: [[0; 256]; 3],
            frames: 0,
            depth: None,
        }
    }
}

impl Image {
    /// One depth frame (float32 metres, little-endian): its statistics, and its codes as the
    /// `gray12le` bytes the encoder takes.
    pub fn add_depth(&mut self, metres: &[u8]) -> Vec<u8> {
        let d = self.depth.get_or_insert_with(Default::default);
        let mut out = Vec::with_capacity(metres.len() / 2);
        for c in metres.chunks_exact(4) {
            let m = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
            d.partial.add(m as f64);
            let q = super::depth::quantize(m);
            d.codes[q as usize] += 1;
            out.extend_from_slice(&q.to_le_bytes());
        }
        self.frames += 1;
        out
    }

    fn depth_summary(d: &Depth, frames: u64) -> Vec<(&'static str, Vec<f64>)> {
        let p = &d.partial;
        let n: u64 = d.codes.iter().sum();
        let at = |i: u64| -> f64 {
            let mut seen = 0;
            for (q, &c) in d.codes.iter().enumerate() {
                seen += c;
                if seen > i {
                    return super::depth::dequantize(q as u16);
                }
            }
            super::depth::dequantize(super::depth::QMAX)
        };
        let mut out = vec![
            ("min", vec![p.min]),
            ("max", vec![p.max]),
            ("mean", vec![p.mean()]),
            ("std", vec![p.std()]),
            ("count", vec![frames as f64]),
        ];
        for (k, q) in QUANTILES {
            let v = if n == 0 {
                f64::NAN
            } else {
                let virt = q * (n - 1) as f64;
                let lo = virt.floor() as u64;
                quantile(&[at(lo), at((lo + 1).min(n - 1))], virt - virt.floor())
            };
            out.push((k, vec![v]));
        }
        out
    }

    /// One HxWx3 rgb8 frame.
    pub fn add(&mut self, rgb: &[u8]) {
        let [r, g, b] = &mut self.hist;
        for px in rgb.chunks_exact(3) {
            r[px[0] as usize] += 1;
            g[px[1] as usize] += 1;
            b[px[2] as usize] += 1;
        }
        self.frames += 1;
    }

    pub fn absorb(&mut self, o: &Image) {
        if let Some(od) = &o.depth {
            let d = self.depth.get_or_insert_with(Default::default);
            d.partial.merge(&od.partial);
            for (x, y) in d.codes.iter_mut().zip(&od.codes) {
                *x += y;
            }
        }
        for (h, oh) in self.hist.iter_mut().zip(&o.hist) {
            for (x, y) in h.iter_mut().zip(oh) {
                *x += y;
            }
        }
        self.frames += o.frames;
    }

    /// Like [`Vector::summary`], one value per channel (LeRobot's shape `[3, 1, 1]`); count is frames.
    pub fn summary(&self) -> Vec<(&'static str, Vec<f64>)> {
        if let Some(d) = &self.depth {
            return Image::depth_summary(d, self.frames);
        }
        let per = |f: &dyn Fn(&[u64; 256]) -> f64| self.hist.iter().map(f).collect::<Vec<f64>>();
        let n = |h: &[u64; 256]| h.iter().sum::<u64>();
        // The value at sorted position i, from the cumulative counts.
        let at = |h: &[u64; 256], i: u64| -> f64 {
            let mut seen = 0;
            for (v, &c) in h.iter().enumerate() {
                seen += c;
                if seen > i {
                    return v as f64;
                }
            }
            255.0
        };
        let mut out = vec![
            (
                "min",
                per(&|h| h.iter().position(|&c| c > 0).unwrap_or(0) as f64 / 255.0),
            ),
            (
                "max",
                per(&|h| h.iter().rposition(|&c| c > 0).unwrap_or(0) as f64 / 255.0),
            ),
            (
                "mean",
                per(&|h| {
                    let s: u128 = h
                        .iter()
                        .enumerate()
                        .map(|(v, &c)| v as u128 * c as u128)
                        .sum();
                    s as f64 / n(h) as f64 / 255.0
                }),
            ),
            (
                "std",
                // Population variance in exact integers: (n*sum(v^2) - sum(v)^2) / n^2.
                per(&|h| {
                    let (mut s, mut s2) = (0u128, 0u128);
                    for (v, &c) in h.iter().enumerate() {
                        s += v as u128 * c as u128;
                        s2 += (v * v) as u128 * c as u128;
                    }
                    let nn = n(h) as u128;
                    let var = (nn * s2 - s * s) as f64 / (nn * nn) as f64;
                    var.sqrt() / 255.0
                }),
            ),
            ("count", vec![self.frames as f64]),
        ];
        for (k, q) in QUANTILES {
            out.push((
                k,
                per(&|h| {
                    // numpy's linear quantile of the sorted values v / 255.
                    let len = n(h);
                    let virt = q * (len - 1) as f64;
                    let lo = virt.floor() as u64;
                    let pair = [at(h, lo) / 255.0, at(h, (lo + 1).min(len - 1)) / 255.0];
                    let t = virt - virt.floor();
                    quantile(&pair, t)
                }),
            ));
        }
        out
    }
}

/// A summary as LeRobot's stats.json writes it: lists per stat; images `[[[v]], ...]`, counts
/// as integers.
pub fn to_json(summary: &[(&str, Vec<f64>)], image: bool) -> Value {
    let mut m = serde_json::Map::new();
    for (k, v) in summary {
        let val = if *k == "count" {
            json!([v[0] as u64])
        } else if image {
            json!(v.iter().map(|x| json!([[x]])).collect::<Vec<_>>())
        } else {
            json!(v)
        };
        m.insert(k.to_string(), val);
    }
    Value::Object(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A multiset's quantiles equal the sorted column's, whatever the repeats and batches.
    #[test]
    fn multiset_quantiles_equal_the_sorted_values() {
        let qs = [0.0, 0.01, 0.1, 0.5, 0.9, 0.99, 1.0];
        let mut x: u64 = 7;
        for (n, distinct) in [
            (1usize, 1u64),
            (2, 2),
            (1000, 7),
            (200_000, 150_000),
            (70_000, 3),
        ] {
            let mut all = Vec::new();
            let mut m = Multiset::default();
            let mut batch = Vec::new();
            for i in 0..n {
                x = x
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let v = ((x >> 33) % distinct) as f64 * 0.25 - 3.0;
                let v = if i % 97 == 0 { -0.0 } else { v };
                all.push(v);
                batch.push(v);
                if batch.len() == 333 {
                    m.extend(&batch);
                    batch.clear();
                }
            }
            m.extend(&batch);
            all.sort_unstable_by(f64::total_cmp);
            let want: Vec<f64> = qs.iter().map(|&q| quantile(&all, q)).collect();
            assert_eq!(m.count(), n as u64);
            let got = m.quantiles(&qs);
            assert_eq!(
                got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                want.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "n {n} distinct {distinct}: {got:?} vs {want:?}"
            );
        }
    }

    #[test]
    fn flat_keeps_every_stat_in_place() {
        let s = summary(&[
            (3, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]),
            (3, [10.0; 9]),
        ]);
        let f = Flat::new(&s);
        for (si, (_, v)) in s.iter().enumerate() {
            assert_eq!(f.get(si), &v[..], "stat {si}");
        }
    }

    /// The histogram statistics equal the ones computed from the sorted values themselves.
    #[test]
    fn image_stats_equal_stats_of_the_pixels() {
        let mut img = Image::default();
        let frame: Vec<u8> = (0..300u32)
            .map(|i| ((i * 37 + i / 3) % 251) as u8)
            .collect();
        img.add(&frame);
        img.add(&frame[..150].repeat(2));
        let s = img.summary();
        for ch in 0..3 {
            let mut v: Vec<f64> = Vec::new();
            for f in [&frame[..], &frame[..150].repeat(2)[..]] {
                for px in f.chunks_exact(3) {
                    v.push(px[ch] as f64 / 255.0);
                }
            }
            let want = summary(&[of_slice(&mut v).1]);
            for ((k, got), (k2, w)) in s.iter().zip(&want) {
                assert_eq!(k, k2);
                if *k == "count" {
                    assert_eq!(got[0], 2.0);
                    continue;
                }
                let (g, w) = (got[ch], w[0]);
                assert!((g - w).abs() <= 1e-15, "{k} ch {ch}: {g} vs {w}");
            }
        }
    }
}
