//! The crate's one random number generator: SplitMix64 (Steele et al., 2014), counter-based
//! and keyed, so that every draw is fixed by a run's seed and the index of what it is drawn
//! for (a transition in `augment`, an episode in `envs` and `eval`), whatever the batch size,
//! the thread count or the slot that runs it.
//!
//! ```
//! use ctdg_infer::rng::Rng;
//!
//! let (mut a, mut b) = (Rng::keyed(7, 42), Rng::keyed(7, 42));
//! assert_eq!(a.next_u64(), b.next_u64());
//! assert!(Rng::keyed(7, 43).below(3) < 3);
//! ```

/// A SplitMix64 stream.
#[derive(Debug, Clone)]
pub struct Rng(u64);

const GOLDEN_GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

impl Rng {
    /// The stream for item `key` of the run keyed by `seed`.
    pub fn keyed(seed: u64, key: u64) -> Rng {
        Rng(mix(seed ^ mix(key.wrapping_add(GOLDEN_GAMMA))))
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(GOLDEN_GAMMA);
        mix(self.0)
    }

    /// Uniform in [0, 1), 53 bits: every value is an exact f64.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [0, 1), 24 bits: every value is an exact f32.
    pub fn uniform_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform in `0..n`, without modulo bias worth the name (Lemire's multiply-shift).
    pub fn below(&mut self, n: u32) -> u32 {
        (((self.next_u64() >> 32) * n as u64) >> 32) as u32
    }

    /// Standard normal, by the Box-Muller transform (Box and Muller, 1958) of two uniforms;
    /// `1 - u` lies in (0, 1], so the logarithm is finite.
    pub fn normal(&mut self) -> f64 {
        let (u, v) = (self.uniform(), self.uniform());
        (-2.0 * (1.0 - u).ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

/// SplitMix64's output function.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
