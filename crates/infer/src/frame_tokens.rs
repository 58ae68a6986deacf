//! The history tokens of the frames a policy saw last.
//!
//! A `lelan_col` policy encodes every frame of its history stack with EfficientNet-B0, one
//! frame at a time (its GroupNorms normalise each frame alone). On a robot the history frame
//! is a frame the policy already saw as its current frame some ticks earlier (the official
//! node: 10 ticks, ≈ 1 s), so its token can be kept instead of recomputed. [`FrameTokens`]
//! keeps the tokens of the last frames by their resized pixels, compared byte for byte: a hit
//! is the same input, so it gives the token the encoder would give again.

use std::collections::VecDeque;
use std::hash::{DefaultHasher, Hash, Hasher};

/// How many frames [`crate::Policy`] keeps by default: the official node's history buffer of
/// 10 ticks plus room for a robot that calls `act` on a few frames between ticks.
pub const DEFAULT_FRAMES: usize = 16;

/// How [`crate::Policy`]'s history cache has served the frames of its history stacks
/// (`lelan_col`), since it was made or last reset.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct HistoryCacheStats {
    /// Frames whose token was kept from an earlier call.
    pub hits: u64,
    /// Frames run through the history encoder.
    pub encoded: u64,
}

/// Tokens of recently seen frames, the first kept first out.
///
/// Not least recently used: a frame is needed from the tick it is current to the tick it is
/// history, and never after, so using it as history must not keep it longer (with LRU and
/// 16 frames a 10-tick history missed from the 17th tick on, measured in `bench --act`).
#[derive(Debug)]
pub(crate) struct FrameTokens {
    capacity: usize,
    /// The first kept first.
    entries: VecDeque<Entry>,
    pub(crate) stats: HistoryCacheStats,
}

#[derive(Debug)]
struct Entry {
    hash: u64,
    pixels: Vec<u8>,
    token: Vec<f32>,
}

fn hash(pixels: &[u8]) -> u64 {
    let mut h = DefaultHasher::new();
    pixels.hash(&mut h);
    h.finish()
}

impl FrameTokens {
    /// An empty cache of at most `capacity` frames (0 keeps nothing).
    pub(crate) fn new(capacity: usize) -> Self {
        Self {
            capacity,
            entries: VecDeque::with_capacity(capacity),
            stats: HistoryCacheStats::default(),
        }
    }

    /// How many frames it keeps at most.
    pub(crate) fn capacity(&self) -> usize {
        self.capacity
    }

    /// The token of a frame with exactly these pixels, if kept.
    pub(crate) fn get(&self, pixels: &[u8]) -> Option<Vec<f32>> {
        let h = hash(pixels);
        self.entries
            .iter()
            .find(|e| e.hash == h && e.pixels == pixels)
            .map(|e| e.token.clone())
    }

    /// Keeps `token` for `pixels`, dropping the first kept frame when full.
    pub(crate) fn insert(&mut self, pixels: Vec<u8>, token: Vec<f32>) {
        if self.capacity == 0 {
            return;
        }
        let h = hash(&pixels);
        self.entries
            .retain(|e| !(e.hash == h && e.pixels == pixels));
        while self.entries.len() >= self.capacity {
            self.entries.pop_front();
        }
        self.entries.push_back(Entry {
            hash: h,
            pixels,
            token,
        });
    }

    /// Forgets every frame and the stats, and keeps at most `capacity` from now on.
    pub(crate) fn reset(&mut self, capacity: usize) {
        self.capacity = capacity;
        self.entries.clear();
        self.stats = HistoryCacheStats::default();
    }

    #[cfg(test)]
    fn len(&self) -> usize {
        self.entries.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_last_frames_first_in_first_out_and_matches_whole_frames() {
        let mut cache = FrameTokens::new(2);
        cache.insert(vec![1, 2, 3], vec![1.0]);
        cache.insert(vec![4, 5, 6], vec![2.0]);
        // Using the first does not keep it longer: it is still the first out.
        assert_eq!(cache.get(&[1, 2, 3]), Some(vec![1.0]));
        cache.insert(vec![7, 8, 9], vec![3.0]);
        assert_eq!(cache.len(), 2);
        assert_eq!(cache.get(&[1, 2, 3]), None);
        assert_eq!(cache.get(&[4, 5, 6]), Some(vec![2.0]));
        assert_eq!(cache.get(&[7, 8, 9]), Some(vec![3.0]));
        // A frame that differs in one byte, or is a prefix, is another frame.
        assert_eq!(cache.get(&[7, 8, 10]), None);
        assert_eq!(cache.get(&[7, 8]), None);
        // The same frame again replaces its token instead of taking a second place.
        cache.insert(vec![7, 8, 9], vec![4.0]);
        assert_eq!(cache.len(), 2);
        assert_eq!(cache.get(&[7, 8, 9]), Some(vec![4.0]));
        assert_eq!(cache.get(&[4, 5, 6]), Some(vec![2.0]));
    }

    #[test]
    fn capacity_zero_keeps_nothing() {
        let mut cache = FrameTokens::new(0);
        cache.insert(vec![1], vec![1.0]);
        assert_eq!(cache.get(&[1]), None);
        cache.reset(1);
        cache.insert(vec![1], vec![1.0]);
        assert_eq!(cache.get(&[1]), Some(vec![1.0]));
        assert_eq!(cache.capacity(), 1);
    }
}
