//! The random stream of a run: a `rand_pcg::Pcg64` seeded from the run's seed. All draws happen
//! on the GA's thread in a fixed order, so the stream depends on the seed alone.
//!
//! Bulk draws spend one Pcg64 word as the key of a SplitMix64 sequence (Steele, Lea and Flood
//! 2014) and expand it ([`Draws::split`]): a 128-bit LCG step costs about 2.5 ns whatever the
//! interleaving, while SplitMix64 words are independent of each other, fill a vector register
//! at a time, and can be made in any order or block (word i is a function of the key and i).

use rand::{RngCore, SeedableRng};
use rand_pcg::Pcg64;

/// A run's random stream.
pub struct Draws {
    rng: Pcg64,
}

impl Draws {
    pub fn new(seed: u64) -> Self {
        Draws {
            rng: Pcg64::seed_from_u64(seed),
        }
    }

    /// A SplitMix64 sequence keyed by the next Pcg64 word.
    pub fn split(&mut self) -> SplitMix {
        SplitMix { key: self.bits() }
    }

    /// 64 raw random bits.
    #[inline(always)]
    pub fn bits(&mut self) -> u64 {
        self.rng.next_u64()
    }

    /// Uniform in [0, 1) with 24 random bits (every value exactly representable).
    #[inline(always)]
    pub fn unit(&mut self) -> f32 {
        (self.bits() >> 40) as f32 * (1.0 / (1u32 << 24) as f32)
    }

    /// Uniform in [0, 1) with 53 random bits.
    #[inline(always)]
    pub fn unit_f64(&mut self) -> f64 {
        (self.bits() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform index in 0..n (n <= 2^32; bias below n / 2^32, irrelevant for selection).
    #[inline(always)]
    pub fn index(&mut self, n: usize) -> usize {
        (((self.bits() >> 32) * n as u64) >> 32) as usize
    }
}

/// SplitMix64's increment (the golden ratio in 64 bits).
const GOLDEN: u64 = 0x9e37_79b9_7f4a_7c15;

/// One SplitMix64 sequence: word `i` (0-based) is SplitMix64's output number i + 1 from the
/// state `key`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SplitMix {
    key: u64,
}

impl SplitMix {
    /// The sequence from word `first` on.
    #[inline(always)]
    pub fn at(self, first: u64) -> Words {
        // The state before word i is key + i golden steps.
        Words {
            state: self.key.wrapping_add(first.wrapping_mul(GOLDEN)),
        }
    }
}

/// A SplitMix64 sequence read in order: one addition and the output mix per word.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Words {
    state: u64,
}

impl Words {
    #[inline(always)]
    pub fn next_word(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GOLDEN);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
}
