//! `dataset_statistics.json` in OpenVLA's format (`get_dataset_statistics` in
//! prismatic/vla/datasets/rlds/utils/data_utils.py): for `action` and `proprio`, per dimension
//! `mean, std, max, min, q01, q99`, and `num_transitions` (steps), `num_trajectories` (episodes).
//!
//! Exact, from the values as stored (float32, widened to float64): mean and population std from
//! exact sums (`crate::derive::stats::Partial`), quantiles numpy's linear ones of every value
//! (kept as a multiset, `crate::sink::lerobot::stats::Multiset`). A shard keeps its sums and
//! values for the merge, which gives the single run's statistics bit for bit.

use std::path::Path;

use serde_json::{json, Value};

use crate::derive::stats::Partial;
use crate::error::{Error, Result};
use crate::sink::lerobot::stats::Multiset;
use crate::sink::Written;

/// The statistics' features and widths: `action` (rel_actions) and `proprio` (robot_obs).
pub const FEATURES: [(&str, usize); 2] = [("action", 7), ("proprio", 15)];

/// A shard's statistics for the merge: its sums (`calvin_shard.json`) and values.
pub const SHARD_VALUES: &str = "calvin_shard_values.npy";

#[derive(Default)]
pub struct Totals {
    columns: Vec<(Partial, Multiset)>,
    pub transitions: u64,
    pub trajectories: u64,
}

impl Totals {
    pub fn new() -> Totals {
        Totals {
            columns: (0..FEATURES.iter().map(|f| f.1).sum())
                .map(|_| Default::default())
                .collect(),
            ..Default::default()
        }
    }

    /// One episode: its actions and states (row after row, 7 and 15 wide).
    pub fn episode(&mut self, action: &[f32], proprio: &[f32]) {
        let (a, p) = self.columns.split_at_mut(FEATURES[0].1);
        for (cols, vals) in [(a, action), (p, proprio)] {
            let w = cols.len();
            for (d, (part, set)) in cols.iter_mut().enumerate() {
                let col: Vec<f64> = vals.iter().skip(d).step_by(w).map(|&x| x as f64).collect();
                for &x in &col {
                    part.add(x);
                }
                set.extend(&col);
            }
        }
        self.transitions += (action.len() / FEATURES[0].1) as u64;
        self.trajectories += 1;
    }

    /// OpenVLA's dictionary.
    pub fn to_json(&mut self) -> Value {
        let mut out = serde_json::Map::new();
        let mut at = 0;
        for (name, w) in FEATURES {
            let cols = &mut self.columns[at..at + w];
            at += w;
            let mut stat = |f: &dyn Fn(&Partial, &mut Multiset) -> f64| -> Value {
                json!(cols.iter_mut().map(|(p, m)| f(p, m)).collect::<Vec<_>>())
            };
            let q = |q: f64| move |_: &Partial, m: &mut Multiset| m.quantiles(&[q])[0];
            out.insert(
                name.into(),
                json!({
                    "mean": stat(&|p, _| p.mean()),
                    "std": stat(&|p, _| p.std()),
                    "max": stat(&|p, _| p.max),
                    "min": stat(&|p, _| p.min),
                    "q01": stat(&q(0.01)),
                    "q99": stat(&q(0.99)),
                }),
            );
        }
        out.insert("num_transitions".into(), json!(self.transitions));
        out.insert("num_trajectories".into(), json!(self.trajectories));
        Value::Object(out)
    }

    /// A shard's record: per column its exact sums and how many (value, count) runs it has in
    /// the values file, written beside it.
    pub fn shard_record(&mut self, values: &Path) -> Result<(Value, Written)> {
        let mut all = Vec::new();
        let cols: Vec<Value> = self
            .columns
            .iter_mut()
            .map(|(p, set)| {
                let runs = set.runs();
                let n = runs.len();
                all.extend(runs);
                json!({"partial": p.to_json(), "runs": n})
            })
            .collect();
        let mut npy = crate::sink::npy::NpyWriter::create(values, "<f8", &[all.len() as u64, 2])?;
        for (v, c) in all {
            npy.push_f64(&[v, c as f64])?;
        }
        Ok((
            json!({"columns": cols, "transitions": self.transitions, "trajectories": self.trajectories}),
            npy.finish()?,
        ))
    }

    /// A shard's record and values joined in.
    pub fn absorb_shard(&mut self, rec: &Value, values: &Path) -> Result<()> {
        let runs = crate::sink::lerobot::merge::read_runs(values)?;
        let cols = rec["columns"].as_array().cloned().unwrap_or_default();
        if cols.len() != self.columns.len() {
            return Err(Error::new(
                values,
                format!(
                    "its record has statistics of {} columns, not {}",
                    cols.len(),
                    self.columns.len()
                ),
            ));
        }
        let mut at = 0usize;
        for ((p, set), c) in self.columns.iter_mut().zip(&cols) {
            // (an empty shard's min and max are infinite: null in JSON)
            if c["partial"]["count"].as_u64() != Some(0) {
                let q = Partial::from_json(&c["partial"])
                    .ok_or_else(|| Error::new(values, "a column's sums are not readable"))?;
                p.merge(&q);
            }
            let n = c["runs"].as_u64().unwrap_or(0) as usize;
            let part = runs
                .get(at..at + n)
                .ok_or_else(|| Error::new(values, "shorter than its shard's record"))?;
            set.absorb_runs(part);
            at += n;
        }
        self.transitions += rec["transitions"].as_u64().unwrap_or(0);
        self.trajectories += rec["trajectories"].as_u64().unwrap_or(0);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two episodes' statistics, numpy's over the same values: `a = [[0..7], [7..14]] / 4`,
    /// `np.mean(a, 0)`, `np.std(a, 0)`, `np.quantile(a, [.01, .99], 0)`.
    #[test]
    fn statistics_are_numpys_over_the_values() {
        let mut t = Totals::new();
        let a1: Vec<f32> = (0..7).map(|x| x as f32 / 4.0).collect();
        let a2: Vec<f32> = (7..14).map(|x| x as f32 / 4.0).collect();
        let p = vec![1.0f32; 15];
        t.episode(&a1, &p);
        t.episode(&a2, &p);
        let j = t.to_json();
        assert_eq!(j["num_transitions"], json!(2));
        assert_eq!(j["num_trajectories"], json!(2));
        // column 0: values 0 and 1.75
        assert_eq!(j["action"]["mean"][0], json!(0.875));
        assert_eq!(j["action"]["std"][0], json!(0.875));
        assert_eq!(j["action"]["min"][0], json!(0.0));
        assert_eq!(j["action"]["max"][0], json!(1.75));
        assert_eq!(j["action"]["q01"][0], json!(0.0175));
        assert_eq!(j["action"]["q99"][0], json!(1.7325));
        assert_eq!(j["proprio"]["std"][3], json!(0.0));
    }
}
