//! Prefix sums over a FIFO of weighted items, for uniform sampling in O(log n).

use std::collections::VecDeque;

/// Cumulative weights of a queue whose items are appended at the back and removed at the front.
///
/// Each item `i` owns the half-open range `[end(i-1), end(i))` of a global counter that only grows,
/// so removing the front item only moves `base`: no other entry changes. Locating a draw is a
/// binary search over the ends, O(log n). Items of weight zero own an empty range and are never
/// located.
#[derive(Debug, Clone, Default)]
pub(crate) struct PrefixIndex {
    ends: VecDeque<u64>,
    base: u64,
}

impl PrefixIndex {
    /// Builds the index of existing items from their weights, front to back.
    pub(crate) fn from_weights(weights: impl IntoIterator<Item = u64>) -> Self {
        let mut index = PrefixIndex::default();
        for w in weights {
            index.push(w);
        }
        index
    }

    pub(crate) fn push(&mut self, weight: u64) {
        let last = self.ends.back().copied().unwrap_or(self.base);
        self.ends.push_back(last + weight);
    }

    pub(crate) fn pop_front(&mut self) {
        if let Some(end) = self.ends.pop_front() {
            self.base = end;
        }
    }

    /// Sum of the weights of the items held.
    pub(crate) fn total(&self) -> u64 {
        self.ends.back().copied().unwrap_or(self.base) - self.base
    }

    /// The item that owns position `u` (0-based, below [`PrefixIndex::total`]) and the offset of
    /// `u` within it.
    pub(crate) fn locate(&self, u: u64) -> Option<(usize, u64)> {
        if u >= self.total() {
            return None;
        }
        let x = self.base + u;
        let i = self.ends.partition_point(|&end| end <= x);
        let start = if i == 0 { self.base } else { self.ends[i - 1] };
        Some((i, x - start))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The naive reference: walk the weights.
    fn naive_locate(weights: &[u64], mut u: u64) -> Option<(usize, u64)> {
        for (i, &w) in weights.iter().enumerate() {
            if u < w {
                return Some((i, u));
            }
            u -= w;
        }
        None
    }

    #[test]
    fn locates_every_position_like_a_linear_walk() {
        let mut weights: VecDeque<u64> = VecDeque::new();
        let mut index = PrefixIndex::default();
        // a fixed pseudo-random pattern of pushes (zero weights included) and front removals
        let mut state = 12345u64;
        for step in 0..400 {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let w = (state >> 33) % 7;
            if step % 5 == 4 && !weights.is_empty() {
                weights.pop_front();
                index.pop_front();
            } else {
                weights.push_back(w);
                index.push(w);
            }
            let flat: Vec<u64> = weights.iter().copied().collect();
            assert_eq!(index.total(), flat.iter().sum::<u64>());
            for u in 0..index.total() + 2 {
                assert_eq!(index.locate(u), naive_locate(&flat, u), "u = {u}");
            }
        }
    }

    #[test]
    fn an_empty_index_locates_nothing() {
        let mut index = PrefixIndex::from_weights([0, 0]);
        assert_eq!(index.total(), 0);
        assert_eq!(index.locate(0), None);
        index.pop_front();
        index.pop_front();
        index.pop_front();
        assert_eq!(index.locate(0), None);
    }
}
