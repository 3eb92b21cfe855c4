//! Data defects that do not stop a run but that CALVIN users hit: frames whose state appears in
//! two splits (CALVIN's issue 40: task_ABCD_D's training holds frames copied from validation).
//! `validate` reports them, `report` shows them. (Annotations outside one recording and
//! overlapping recordings are the source's problems; an `embeddings.npy` whose tasks differ from
//! `auto_lang_ann.npy`'s is a split warning, see source/calvin.)

use std::collections::HashMap;
use std::fmt;
use std::hash::Hasher;

use crate::model::Frame;

/// A frame's state as a key: xxh3-64 of the bits of its robot_obs and scene_obs (15 + 24
/// float64). Two frames of separate recordings with equal keys hold bit-identical states: a
/// teleoperated arm never returns to the same 39 float64 values, so they are copies.
pub fn state_key(fr: &Frame) -> u64 {
    let mut h = twox_hash::XxHash3_64::default();
    for v in fr.robot_obs.iter().chain(&fr.scene_obs) {
        h.write(&v.to_bits().to_le_bytes());
    }
    h.finish()
}

/// The state keys of every frame read, per split: 16 bytes a frame (38 MB for task_ABCD_D).
#[derive(Default)]
pub struct StateKeys {
    splits: Vec<(String, Vec<(u64, u64)>)>,
}

/// Frames of split `b` whose state equals a frame of split `a`.
#[derive(Debug, Clone, PartialEq)]
pub struct Duplicate {
    pub a: String,
    pub b: String,
    pub count: u64,
    /// The first pair by `b`'s frame id: (frame of `a`, frame of `b`).
    pub first: (u64, u64),
}

impl fmt::Display for Duplicate {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} frames of {} hold the same robot_obs and scene_obs as frames of {} (first: {} \
             frame {} = {} frame {}): one split's frames copied into the other (CALVIN's \
             task_ABCD_D holds validation frames in training, mees/calvin issue 40); a model \
             trained on {} has seen them",
            self.count, self.b, self.a, self.b, self.first.1, self.a, self.first.0, self.a
        )
    }
}

impl StateKeys {
    /// `(frame id, key)` pairs of one split (more may follow for the same split).
    pub fn add(&mut self, split: &str, keys: impl IntoIterator<Item = (u64, u64)>) {
        match self.splits.iter_mut().find(|(s, _)| s == split) {
            Some((_, v)) => v.extend(keys),
            None => self
                .splits
                .push((split.to_string(), keys.into_iter().collect())),
        }
    }

    /// Every pair of splits that share states, in split order.
    pub fn duplicates(&self) -> Vec<Duplicate> {
        let mut out = Vec::new();
        for (i, (a, ka)) in self.splits.iter().enumerate() {
            let index: HashMap<u64, u64> = ka.iter().map(|&(f, k)| (k, f)).collect();
            for (b, kb) in &self.splits[i + 1..] {
                let mut hits: Vec<(u64, u64)> = kb
                    .iter()
                    .filter_map(|&(f, k)| index.get(&k).map(|&fa| (fa, f)))
                    .collect();
                if hits.is_empty() {
                    continue;
                }
                hits.sort_unstable_by_key(|&(_, fb)| fb);
                out.push(Duplicate {
                    a: a.clone(),
                    b: b.clone(),
                    count: hits.len() as u64,
                    first: hits[0],
                });
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(id: u64, x: f64) -> Frame {
        let mut f = Frame {
            frame: id,
            robot_obs: [0.0; 15],
            scene_obs: [0.0; 24],
            actions: [0.0; 7],
            rel_actions: [0.0; 7],
        };
        f.robot_obs[0] = x;
        f
    }

    #[test]
    fn frames_shared_by_two_splits_are_found_and_nothing_else() {
        let mut k = StateKeys::default();
        k.add(
            "training",
            (0..10).map(|i| (i, state_key(&frame(i, i as f64)))),
        );
        k.add(
            "validation",
            (100..105).map(|i| (i, state_key(&frame(i, 0.5 + i as f64)))),
        );
        assert!(k.duplicates().is_empty());
        // two validation frames copied into training, as task_ABCD_D holds them
        k.add(
            "training",
            [
                (20, state_key(&frame(0, 103.5))),
                (21, state_key(&frame(0, 101.5))),
            ],
        );
        let d = k.duplicates();
        assert_eq!(d.len(), 1);
        assert_eq!(
            (d[0].a.as_str(), d[0].b.as_str(), d[0].count),
            ("training", "validation", 2)
        );
        assert_eq!(d[0].first, (21, 101));
        // -0.0 and 0.0 are different bits: not a copy
        let (p, n) = (frame(1, 0.0), frame(2, -0.0));
        assert_ne!(state_key(&p), state_key(&n));
    }
}
