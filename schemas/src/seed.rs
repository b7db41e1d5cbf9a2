//! Seed derivation: one run seed, an independent stream per consumer.
//!
//! Every service draws from its own generator, seeded from the run's seed and a label
//! ("learner", "teacher", …). No stream depends on message timing or on which process
//! holds which core, which is what makes a run reproducible in one process or in four.

/// SplitMix64's finaliser: a bijective mix with good avalanche.
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed of the stream `label` under `seed`. FNV-1a over the label keeps it stable
/// across Rust versions (unlike `std`'s hasher).
pub fn derive(seed: u64, label: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in label.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    mix64(seed ^ mix64(h))
}

#[cfg(test)]
mod tests {
    #[test]
    fn streams_differ_by_label_and_seed() {
        assert_ne!(super::derive(7, "learner"), super::derive(7, "teacher"));
        assert_ne!(super::derive(7, "learner"), super::derive(8, "learner"));
        assert_eq!(super::derive(7, "learner"), super::derive(7, "learner"));
    }
}
