//! Time as data: the core never reads a clock, the caller passes `now`.

/// A point in time in microseconds since an arbitrary epoch (the board's
/// boot, the emulator's start).
///
/// `u64` microseconds never wrap in practice (584 000 years), so there is no
/// wrap-around arithmetic to get wrong; on the STM32F411 the board extends a
/// 32-bit timer in its overflow interrupt.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Default, Hash)]
pub struct Ticks(pub u64);

impl Ticks {
    /// The epoch.
    pub const ZERO: Ticks = Ticks(0);

    /// From microseconds.
    pub const fn from_us(us: u64) -> Self {
        Ticks(us)
    }

    /// From milliseconds.
    pub const fn from_ms(ms: u64) -> Self {
        Ticks(ms.saturating_mul(1000))
    }

    /// Microseconds since the epoch.
    pub const fn as_us(self) -> u64 {
        self.0
    }

    /// `self + ms` milliseconds (saturating).
    pub const fn plus_ms(self, ms: u32) -> Self {
        Ticks(self.0.saturating_add(ms as u64 * 1000))
    }

    /// `self + us` microseconds (saturating).
    pub const fn plus_us(self, us: u64) -> Self {
        Ticks(self.0.saturating_add(us))
    }

    /// Microseconds elapsed from `earlier` to `self`; 0 if `earlier` is later
    /// (a caller passing time backwards must not trigger timeouts).
    pub const fn us_since(self, earlier: Ticks) -> u64 {
        self.0.saturating_sub(earlier.0)
    }

    /// Milliseconds elapsed from `earlier` to `self` (saturating, rounded down).
    pub const fn ms_since(self, earlier: Ticks) -> u64 {
        self.us_since(earlier) / 1000
    }
}

#[cfg(feature = "defmt")]
impl defmt::Format for Ticks {
    fn format(&self, f: defmt::Formatter) {
        defmt::write!(f, "{=u64}us", self.0)
    }
}
