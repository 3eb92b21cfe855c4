//! Column statistics: count, mean, std (population), min, max, and the 1/10/50/90/99 % quantiles.
//!
//! Mean and std come from mergeable partials that are exact: the sums of x and of x² are kept as
//! non-overlapping float expansions (Shewchuk; CPython's `math.fsum`), with each x² split exactly
//! into two floats by FMA. Merging shards adds expansions, so a sharded run gives bit-identical
//! mean/std/min/max; the final values are computed once from the exact sums in double-double.
//! Quantiles are exact (all values are kept and sorted: 8 bytes per value), with numpy's
//! default `linear` method.

use serde_json::{json, Value};

/// A sum kept exactly as non-overlapping partials of increasing magnitude.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ExactSum {
    partials: Vec<f64>,
}

impl ExactSum {
    pub fn add(&mut self, mut x: f64) {
        let mut i = 0;
        for j in 0..self.partials.len() {
            let mut y = self.partials[j];
            if x.abs() < y.abs() {
                std::mem::swap(&mut x, &mut y);
            }
            let hi = x + y;
            let lo = y - (hi - x);
            if lo != 0.0 {
                self.partials[i] = lo;
                i += 1;
            }
            x = hi;
        }
        self.partials.truncate(i);
        self.partials.push(x);
    }

    pub fn merge(&mut self, other: &ExactSum) {
        for &p in &other.partials {
            self.add(p);
        }
    }

    /// The correctly rounded value (CPython's `fsum` rounding).
    pub fn value(&self) -> f64 {
        let p = &self.partials;
        let mut n = p.len();
        if n == 0 {
            return 0.0;
        }
        n -= 1;
        let mut hi = p[n];
        let mut lo = 0.0;
        while n > 0 {
            let x = hi;
            n -= 1;
            let y = p[n];
            hi = x + y;
            let yr = hi - x;
            lo = y - yr;
            if lo != 0.0 {
                break;
            }
        }
        if n > 0 && ((lo < 0.0 && p[n - 1] < 0.0) || (lo > 0.0 && p[n - 1] > 0.0)) {
            let y = lo * 2.0;
            let x = hi + y;
            if y == x - hi {
                hi = x;
            }
        }
        hi
    }

    /// The exact value as a double-double (hi + lo), both correctly rounded.
    fn dd(&self) -> (f64, f64) {
        let hi = self.value();
        let mut rest = self.clone();
        rest.add(-hi);
        (hi, rest.value())
    }

    /// The one expansion of this exact value that repeated rounding gives (largest last):
    /// equal sums print equal, whatever order their terms were added in (a sharded run's
    /// stats.json is byte-identical to the single run's).
    pub fn canonical(&self) -> Vec<f64> {
        let mut rest = self.clone();
        let mut out = Vec::new();
        loop {
            let v = rest.value();
            if v == 0.0 {
                break;
            }
            out.push(v);
            if !v.is_finite() || out.len() > 64 {
                break;
            }
            rest.add(-v);
        }
        out.reverse();
        out
    }

    pub fn from_partials(p: &[f64]) -> Self {
        let mut s = ExactSum::default();
        p.iter().for_each(|&x| s.add(x));
        s
    }
}

/// Mergeable partial statistics of one column.
#[derive(Debug, Clone, PartialEq)]
pub struct Partial {
    pub count: u64,
    pub min: f64,
    pub max: f64,
    pub sum: ExactSum,
    pub sum_sq: ExactSum,
}

impl Default for Partial {
    fn default() -> Self {
        Partial {
            count: 0,
            min: f64::INFINITY,
            max: f64::NEG_INFINITY,
            sum: ExactSum::default(),
            sum_sq: ExactSum::default(),
        }
    }
}

/// min in IEEE total order (-0.0 below 0.0), NaN ignored: the same whatever the order of the
/// values (f64::min may return either zero).
fn lesser(a: f64, b: f64) -> f64 {
    if b.is_nan() || (!a.is_nan() && a.total_cmp(&b).is_le()) {
        a
    } else {
        b
    }
}

fn greater(a: f64, b: f64) -> f64 {
    if b.is_nan() || (!a.is_nan() && a.total_cmp(&b).is_ge()) {
        a
    } else {
        b
    }
}

// double-double helpers (Dekker/Knuth), exact with FMA
fn two_sum(a: f64, b: f64) -> (f64, f64) {
    let s = a + b;
    let bb = s - a;
    (s, (a - (s - bb)) + (b - bb))
}
fn dd_add(a: (f64, f64), b: (f64, f64)) -> (f64, f64) {
    let (s, e) = two_sum(a.0, b.0);
    let e = e + a.1 + b.1;
    two_sum(s, e)
}
fn dd_mul(a: (f64, f64), b: (f64, f64)) -> (f64, f64) {
    let p = a.0 * b.0;
    let e = a.0.mul_add(b.0, -p) + (a.0 * b.1 + a.1 * b.0);
    two_sum(p, e)
}
fn dd_div(a: (f64, f64), b: f64) -> (f64, f64) {
    let q = a.0 / b;
    let r = dd_add(a, dd_mul((q, 0.0), (-b, 0.0)));
    two_sum(q, r.0 / b)
}

impl Partial {
    pub fn add(&mut self, x: f64) {
        self.count += 1;
        self.min = lesser(self.min, x);
        self.max = greater(self.max, x);
        self.sum.add(x);
        let sq = x * x;
        self.sum_sq.add(sq);
        self.sum_sq.add(x.mul_add(x, -sq)); // x² exactly = sq + error
    }

    pub fn merge(&mut self, o: &Partial) {
        self.count += o.count;
        self.min = lesser(self.min, o.min);
        self.max = greater(self.max, o.max);
        self.sum.merge(&o.sum);
        self.sum_sq.merge(&o.sum_sq);
    }

    pub fn mean(&self) -> f64 {
        dd_div(self.sum.dd(), self.count as f64).0
    }

    /// Population standard deviation: sqrt((Σx² - (Σx)²/n) / n), in double-double.
    pub fn std(&self) -> f64 {
        let n = self.count as f64;
        let s1 = self.sum.dd();
        let s2 = self.sum_sq.dd();
        let t = dd_div(dd_mul(s1, s1), n);
        let var = dd_div(dd_add(s2, (-t.0, -t.1)), n).0;
        var.max(0.0).sqrt()
    }

    pub fn to_json(&self) -> Value {
        json!({"count": self.count, "min": self.min, "max": self.max,
               "sum_partials": self.sum.canonical(), "sum_sq_partials": self.sum_sq.canonical()})
    }

    pub fn from_json(v: &Value) -> Option<Partial> {
        let arr = |k: &str| {
            v[k].as_array()
                .map(|a| a.iter().filter_map(|x| x.as_f64()).collect::<Vec<_>>())
        };
        Some(Partial {
            count: v["count"].as_u64()?,
            min: v["min"].as_f64()?,
            max: v["max"].as_f64()?,
            sum: ExactSum::from_partials(&arr("sum_partials")?),
            sum_sq: ExactSum::from_partials(&arr("sum_sq_partials")?),
        })
    }
}

pub const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// numpy's `quantile(..., method='linear')` of sorted values, with its `_lerp`.
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    let n = sorted.len();
    if n == 0 {
        return f64::NAN;
    }
    let virt = q * (n - 1) as f64;
    let i = virt.floor();
    let t = virt - i;
    let lo = i as usize;
    let hi = (lo + 1).min(n - 1);
    let (a, b) = (sorted[lo], sorted[hi]);
    let d = b - a;
    let r = a + d * t;
    if t >= 0.5 {
        b - d * (1.0 - t)
    } else {
        r
    }
}

/// One column's full statistics (partials plus kept values for exact quantiles).
#[derive(Debug, Default)]
pub struct Column {
    pub partial: Partial,
    pub values: Vec<f64>,
}

impl Column {
    pub fn add(&mut self, x: f64) {
        self.partial.add(x);
        self.values.push(x);
    }

    pub fn summary(&mut self) -> Value {
        self.values.sort_by(f64::total_cmp);
        let mut m = serde_json::Map::new();
        let p = &self.partial;
        m.insert("count".into(), json!(p.count));
        m.insert("mean".into(), json!(p.mean()));
        m.insert("std".into(), json!(p.std()));
        m.insert("min".into(), json!(p.min));
        m.insert("max".into(), json!(p.max));
        for (k, q) in QUANTILES {
            m.insert(k.into(), json!(quantile(&self.values, q)));
        }
        Value::Object(m)
    }
}

/// What a stats.json says besides its numbers, in the order it says it.
pub struct Meta {
    pub split: String,
    pub frames: u64,
    pub episodes: usize,
    pub source: String,
    /// The split's [`crate::source::Split::episodes_fingerprint`].
    pub fingerprint: String,
    pub scene_diff: Value,
    pub block_order: Value,
    pub skip_bad: bool,
    pub problems: Value,
}

/// stats.json of one split: `columns` (summaries, exact quantiles), CALVIN's normalisation
/// vectors over raw `scene_obs`, and the exact `partials`. One function for a run and for a
/// merge of shards, so that both print the same bytes.
pub fn document(m: &Meta, names: &[String], cols: &mut [Column], raw_scene: &[Partial]) -> Value {
    use rayon::prelude::*;
    let summaries: Vec<Value> = cols.par_iter_mut().map(|c| c.summary()).collect();
    let mut columns = serde_json::Map::new();
    let mut partials = serde_json::Map::new();
    for ((n, c), summary) in names.iter().zip(cols.iter()).zip(summaries) {
        partials.insert(n.clone(), c.partial.to_json());
        columns.insert(n.clone(), summary);
    }
    let ro: Vec<&Partial> = cols[..15].iter().map(|c| &c.partial).collect();
    let act: Vec<&Partial> = cols[39..46].iter().map(|c| &c.partial).collect();
    let calvin = json!({
        "robot_obs": {"mean": ro.iter().map(|p| p.mean()).collect::<Vec<_>>(), "std": ro.iter().map(|p| p.std()).collect::<Vec<_>>()},
        "scene_obs": {"mean": raw_scene.iter().map(|p| p.mean()).collect::<Vec<_>>(), "std": raw_scene.iter().map(|p| p.std()).collect::<Vec<_>>(),
                      "note": "CALVIN's raw scene_obs (scene-dependent block slots), as CALVIN's loaders normalise it"},
        "act_min_bound": act.iter().map(|p| p.min).collect::<Vec<_>>(),
        "act_max_bound": act.iter().map(|p| p.max).collect::<Vec<_>>(),
    });
    json!({
        "split": m.split,
        "frames": m.frames,
        "episodes": m.episodes,
        "source": m.source,
        "split_fingerprint": m.fingerprint,
        "tool": "calvin-tool", "version": env!("CARGO_PKG_VERSION"),
        "scene_diff": m.scene_diff,
        "block_order": m.block_order,
        "std": "population (ddof = 0)",
        "quantiles": "exact, numpy's linear method",
        "columns": Value::Object(columns),
        "calvin": calvin,
        "partials": Value::Object(partials),
        "skip_bad": m.skip_bad,
        "problems": m.problems,
    })
}

/// CALVIN's statistics.yaml from a stats.json's `calvin` block.
pub fn calvin_yaml(doc: &Value) -> String {
    // `{:?}` prints the shortest text that parses back to the same f64 (YAML reads it as a float)
    fn list(v: &Value, indent: &str) -> String {
        v.as_array()
            .into_iter()
            .flatten()
            .filter_map(|x| x.as_f64())
            .map(|x| format!("{indent}- {x:?}\n"))
            .collect()
    }
    let target = "calvin_models.calvin_agent.utils.transforms.NormalizeVector";
    let c = &doc["calvin"];
    let mut y = String::new();
    for key in ["robot_obs", "scene_obs"] {
        y += &format!(
            "{key}:\n- _target_: {target}\n  mean:\n{}  std:\n{}",
            list(&c[key]["mean"], "  "),
            list(&c[key]["std"], "  ")
        );
    }
    y += &format!(
        "act_min_bound:\n{}act_max_bound:\n{}",
        list(&c["act_min_bound"], ""),
        list(&c["act_max_bound"], "")
    );
    y
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data() -> Vec<f64> {
        let mut x = 0x2545F4914F6CDD1Du64;
        (0..10_000)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                0.46 + (x >> 11) as f64 / (1u64 << 53) as f64 * 1e-5
            })
            .collect()
    }

    #[test]
    fn sharded_partials_combine_bit_for_bit() {
        let v = data();
        let mut whole = Partial::default();
        v.iter().for_each(|&x| whole.add(x));
        let mut merged = Partial::default();
        for shard in v.chunks(777).rev() {
            let mut p = Partial::default();
            shard.iter().for_each(|&x| p.add(x));
            let p = Partial::from_json(&p.to_json()).unwrap(); // through JSON, as stats.json carries them
            merged.merge(&p);
        }
        assert_eq!(
            (merged.count, merged.min, merged.max),
            (whole.count, whole.min, whole.max)
        );
        assert_eq!(merged.mean().to_bits(), whole.mean().to_bits());
        assert_eq!(merged.std().to_bits(), whole.std().to_bits());
        // and they print the same: stats.json of a merge is byte-identical to one run's
        assert_eq!(merged.to_json(), whole.to_json());
        assert!(whole.sum.canonical().len() > 1);
    }

    #[test]
    fn min_and_max_of_signed_zeros_do_not_depend_on_order() {
        let mut a = Partial::default();
        let mut b = Partial::default();
        [0.0, -0.0, 1.0].iter().for_each(|&x| a.add(x));
        [1.0, -0.0, 0.0].iter().for_each(|&x| b.add(x));
        assert_eq!(a.min.to_bits(), (-0.0f64).to_bits());
        assert_eq!(b.min.to_bits(), (-0.0f64).to_bits());
        let mut c = Partial::default();
        [-0.0, 0.0, f64::NAN].iter().for_each(|&x| c.add(x));
        assert_eq!(
            (c.min.to_bits(), c.max.to_bits()),
            ((-0.0f64).to_bits(), 0.0f64.to_bits())
        );
    }

    #[test]
    fn std_is_accurate_when_the_mean_dwarfs_the_spread() {
        // 0.46 +- 3e-6: the naive E[x²] - mean² formula loses most digits here
        let v = data();
        let n = v.len() as f64;
        let mut p = Partial::default();
        v.iter().for_each(|&x| p.add(x));
        let mean = v.iter().sum::<f64>() / n;
        let var: f64 = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
        assert!(
            (p.std() - var.sqrt()).abs() <= 1e-9 * var.sqrt(),
            "{} vs {}",
            p.std(),
            var.sqrt()
        );
        assert!((p.mean() - mean).abs() <= 1e-15);
    }

    #[test]
    fn exact_sum_is_exact() {
        let mut s = ExactSum::default();
        for x in [1e100, 1.0, -1e100, 1e-100] {
            s.add(x);
        }
        assert_eq!(s.value(), 1.0 + 1e-100);
        assert_eq!(s.value(), 1.0);
    }

    #[test]
    fn quantiles_follow_numpy_linear() {
        let v = [1.0, 2.0, 3.0, 4.0];
        // np.quantile([1,2,3,4], [0.01, 0.5, 0.99]) == [1.03, 2.5, 3.97]
        assert_eq!(quantile(&v, 0.5), 2.5);
        assert!((quantile(&v, 0.01) - 1.03).abs() < 1e-15);
        assert!((quantile(&v, 0.99) - 3.97).abs() < 1e-15);
    }
}
