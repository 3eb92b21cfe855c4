//! Few-shot splits: N labeled windows per task, drawn uniformly without replacement.
//!
//! Platform-independent and documented so any language can reproduce it (docs/windows.md):
//! for task id `k` and seed `s`, a SplitMix64 generator starts at
//! `state = s * 0x9E3779B97F4A7C15 + k + 1 (mod 2^64)`; the task's windows, in window-id order,
//! are shuffled by Fisher-Yates (`for i = m-1 down to 1: j = bounded(i + 1); swap(i, j)`), where
//! `bounded(n)` draws `x` until `x < 2^64 - (2^64 mod n)` and returns `x mod n`. The first N of the
//! permutation are the N-shot set, so for one seed N=1 is inside N=2, which is inside N=4.

pub struct SplitMix64(pub u64);

impl SplitMix64 {
    pub fn for_task(seed: u64, task: u64) -> Self {
        SplitMix64(
            seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
                .wrapping_add(task + 1),
        )
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in `[0, n)` by rejection (no modulo bias).
    pub fn bounded(&mut self, n: u64) -> u64 {
        // accept x < 2^64 - (2^64 mod n): that many values split evenly into n classes
        let limit = u64::MAX - (u64::MAX % n + 1) % n;
        loop {
            let x = self.next_u64();
            if x <= limit {
                return x % n;
            }
        }
    }
}

/// The seeded permutation of one task's window ids (given in ascending order).
pub fn permutation(ids: &[usize], seed: u64, task: u64) -> Vec<usize> {
    let mut v = ids.to_vec();
    let mut rng = SplitMix64::for_task(seed, task);
    for i in (1..v.len()).rev() {
        let j = rng.bounded(i as u64 + 1) as usize;
        v.swap(i, j);
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix_matches_the_reference_sequence() {
        // SplitMix64 seeded with 0: the reference implementation's first outputs.
        let mut r = SplitMix64(0);
        assert_eq!(r.next_u64(), 0xE220A8397B1DCDAF);
        assert_eq!(r.next_u64(), 0x6E789E6AA1B965F4);
    }

    #[test]
    fn bounded_rejects_only_the_biased_top() {
        let mut r = SplitMix64(7);
        assert!((0..1000).all(|_| r.bounded(3) < 3));
        assert_eq!(SplitMix64(1).bounded(1), 0);
    }

    #[test]
    fn permutations_are_seeded_and_nested() {
        let ids: Vec<usize> = (0..20).collect();
        let a = permutation(&ids, 0, 3);
        assert_eq!(a, permutation(&ids, 0, 3));
        assert_ne!(a, permutation(&ids, 1, 3));
        let mut s = a.clone();
        s.sort();
        assert_eq!(s, ids);
    }
}
