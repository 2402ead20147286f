//! Seeded bus faults: bit errors and NAKs at a rate, targets that go silent.

use crate::rng::Rng64;

/// A target address that stops answering (never ACKs, never sees a byte)
/// from `from_ns` of emulated bus time on: a dead or unplugged joint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SilentTarget {
    /// 7-bit address that goes silent (its general-call reception stops too).
    pub address: u8,
    /// Emulated time in ns from which it is silent.
    pub from_ns: u64,
}

/// What the fault injector does; all rates are probabilities in [0, 1].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BusFaults {
    /// Probability that any one bit on the wire (address, data, either
    /// direction) is flipped. Receivers see the flipped byte.
    pub bit_error_rate: f64,
    /// Probability that any one acknowledged byte (address or written data)
    /// is NAKed instead, as if the target missed it.
    pub nak_rate: f64,
    /// Targets that stop answering at a given time.
    pub silent: Vec<SilentTarget>,
}

impl BusFaults {
    /// No faults at all.
    pub fn none() -> Self {
        Self::default()
    }

    pub(crate) fn is_silent(&self, address: u8, now_ns: u64) -> bool {
        self.silent
            .iter()
            .any(|s| s.address == address && now_ns >= s.from_ns)
    }
}

/// Applies [`BusFaults`] with its own seeded stream.
#[derive(Debug, Clone)]
pub(crate) struct FaultInjector {
    pub cfg: BusFaults,
    rng: Rng64,
}

impl FaultInjector {
    pub fn new(cfg: BusFaults, seed: u64) -> Self {
        Self {
            cfg,
            rng: Rng64::new(seed),
        }
    }

    /// Flips each bit of `byte` with the configured rate; returns the wire byte.
    pub fn corrupt(&mut self, byte: u8) -> u8 {
        if self.cfg.bit_error_rate <= 0.0 {
            return byte;
        }
        let mut out = byte;
        for bit in 0..8 {
            if self.rng.chance(self.cfg.bit_error_rate) {
                out ^= 1 << bit;
            }
        }
        out
    }

    /// True when this acknowledge should be turned into a NAK.
    pub fn inject_nak(&mut self) -> bool {
        self.rng.chance(self.cfg.nak_rate)
    }
}
