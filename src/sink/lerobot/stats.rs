//! LeRobot's statistics (`min, max, mean, std, count, q01..q99`), exact: of the values as stored
//! (float32 state widened to float64), population std, numpy's linear quantiles of every value.
//! Images per channel on value / 255, from 256-bin histograms (exact for uint8 pixels).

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
}

impl Default for Image {
    fn default() -> Self {
        Image {
            hist: [[0; 256]; 3],
            frames: 0,
        }
    }
}

impl Image {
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
        for (h, oh) in self.hist.iter_mut().zip(&o.hist) {
            for (x, y) in h.iter_mut().zip(oh) {
                *x += y;
            }
        }
        self.frames += o.frames;
    }

    /// Like [`Vector::summary`], one value per channel (LeRobot's shape `[3, 1, 1]`); count is frames.
    pub fn summary(&self) -> Vec<(&'static str, Vec<f64>)> {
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
