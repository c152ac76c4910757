//! The one random number generator of prc: ChaCha with 12 rounds (`rand_chacha`), named explicitly.
//! `rand`'s `StdRng` documents that its algorithm may change between versions, and every result here
//! (datasets, preference pairs, initial weights, minibatches, evaluation episodes) is a function of a
//! seed: the generator is part of what a result means. Seeded from a `u64` by `rand_core`'s fixed
//! expansion (`SeedableRng::seed_from_u64`). The stream is pinned by a test against fixed values, so a
//! dependency update that changed it would fail the tests rather than change results silently.
//! (It is the generator `StdRng` was in rand 0.9: replacing that name changed no result.)

pub use rand_chacha::ChaCha12Rng;

#[cfg(test)]
mod tests {
    use super::ChaCha12Rng;
    use rand::{Rng, RngCore, SeedableRng};

    #[test]
    fn the_stream_of_a_seed_is_fixed() {
        let mut rng = ChaCha12Rng::seed_from_u64(0);
        let words: Vec<u64> = (0..3).map(|_| rng.next_u64()).collect();
        assert_eq!(words, EXPECTED_SEED0, "{words:#x?}");
        let mut rng = ChaCha12Rng::seed_from_u64(42);
        let x: f64 = rng.random();
        assert_eq!(x.to_bits(), EXPECTED_SEED42_F64, "{x}");
    }

    const EXPECTED_SEED0: [u64; 3] = [0xbb2a3fb2cd2c6f7f, 0xc6017c948e27697b, 0x069dc102cf310a16];
    const EXPECTED_SEED42_F64: u64 = 0x3fe0d98eec6444e4; // 0.5265574090027738
}
