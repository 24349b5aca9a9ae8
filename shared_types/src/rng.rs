//! SplitMix64, the one small deterministic generator of the workspace (simulator worlds,
//! synthetic test scenes, the learner's exploration). Runs must give the same result bit for
//! bit for the same seed on every machine, so the project owns its generator instead of
//! depending on a crate whose streams may change between versions.

/// SplitMix64: 64-bit state, fast, good enough statistical quality for simulation and tests.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// The salt of [`SplitMix64::new`].
    pub const DEFAULT_SALT: u64 = 0x9E37_79B9_7F4A_7C15;

    /// The generator for `seed` (salted with [`SplitMix64::DEFAULT_SALT`]).
    pub const fn new(seed: u64) -> Self {
        Self::salted(seed, Self::DEFAULT_SALT)
    }

    /// The generator whose state starts at `seed ^ salt`: users that must not share streams
    /// for the same seed salt them differently.
    pub const fn salted(seed: u64, salt: u64) -> Self {
        SplitMix64(seed ^ salt)
    }

    /// A generator for a named sub-stream, so adding draws to one part of a generation does
    /// not shift every other part.
    pub fn fork(&self, stream: u64) -> Self {
        let mut r = SplitMix64(self.0 ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03));
        r.next_u64();
        r
    }

    /// The generator's whole state, to save it (a training checkpoint) and go on from it
    /// later with [`SplitMix64::from_state`].
    pub const fn state(&self) -> u64 {
        self.0
    }

    /// The generator whose state is `state` (from [`SplitMix64::state`]).
    pub const fn from_state(state: u64) -> Self {
        SplitMix64(state)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1), 24 bits.
    pub fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }

    /// Uniform integer in [0, n) (0 when n is 0).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }

    /// Uniform integer in [lo, hi] (inclusive; lo when hi <= lo).
    pub fn int(&mut self, lo: u32, hi: u32) -> u32 {
        if hi <= lo {
            return lo;
        }
        lo + (self.next_u64() % (hi - lo + 1) as u64) as u32
    }

    /// True with probability p.
    pub fn chance(&mut self, p: f32) -> bool {
        self.unit() < p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_stream_is_splitmix64_from_the_salted_seed() {
        // Reference value of SplitMix64 from state 0 (the published test vector's first output).
        let mut r = SplitMix64::salted(0, 0);
        assert_eq!(r.next_u64(), 0xE220_A839_7B1D_CDAF);
        let (mut a, mut b) = (SplitMix64::new(3), SplitMix64::salted(3, 1));
        assert_ne!(a.next_u64(), b.next_u64());
        let u = SplitMix64::new(9).unit();
        assert!((0.0..1.0).contains(&u));
    }
}
