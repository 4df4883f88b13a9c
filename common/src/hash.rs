//! SplitMix64's finaliser, the one integer hash the processes share (environment seeds, dropout keys,
//! the tests' deterministic draws).

/// The golden-ratio increment of SplitMix64.
pub const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

/// SplitMix64's output for state `x` (the state advanced by [`GOLDEN`], then mixed): a bijection of
/// `u64` that spreads every input bit over the output.
pub fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(GOLDEN);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
