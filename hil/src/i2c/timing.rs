//! Wire-time model for one I2C transaction.
//!
//! The bus asks a [`WireTiming`] how long the bits it actually clocked took;
//! the shape is built from what happened (a NAK ends a transaction early), so
//! the emulated time of a failed transfer is what the real bus would spend.
//! [`Um10204Timing`] is a stand-alone model from the I2C specification
//! (NXP UM10204 table 10 minima); the arm plugs in the protocol crate's model
//! through the same trait so there is one timing source of truth per build.

/// One segment of a transaction: the address byte (with R/W bit) followed by
/// `data_bytes` data bytes, each 9 clocks including the (N)ACK bit. The first
/// segment is preceded by START, the others by a repeated START.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Segment {
    /// True for a read (R/W bit 1).
    pub read: bool,
    /// Data bytes clocked after the address byte (0 when the address was NAKed).
    pub data_bytes: usize,
}

/// The clocked shape of one transaction, START to STOP.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TxShape<'a> {
    /// Segments in order; empty = nothing happened on the wire.
    pub segments: &'a [Segment],
}

/// Converts a transaction's clocked shape to wire time.
pub trait WireTiming {
    /// Bus clock in Hz (reported in logs and used by [`Um10204Timing`]).
    fn clock_hz(&self) -> u32;
    /// Time in ns from START to the end of the bus-free time after STOP,
    /// without clock stretching (the bus adds that separately).
    fn transaction_ns(&self, shape: &TxShape<'_>) -> u64;
}

/// The UM10204 minimum timings for one speed mode, in ns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Um10204Timing {
    /// SCL clock in Hz.
    pub clock_hz: u32,
    /// tHD;STA: hold after (repeated) START.
    pub hd_sta_ns: u32,
    /// tSU;STA: set-up of a repeated START.
    pub su_sta_ns: u32,
    /// tSU;STO: set-up of STOP.
    pub su_sto_ns: u32,
    /// tBUF: bus free between STOP and the next START.
    pub buf_ns: u32,
}

impl Um10204Timing {
    /// Standard mode, 100 kHz.
    pub const STANDARD: Self = Self {
        clock_hz: 100_000,
        hd_sta_ns: 4_000,
        su_sta_ns: 4_700,
        su_sto_ns: 4_000,
        buf_ns: 4_700,
    };
    /// Fast mode, 400 kHz (the Navi-Robot bus, hardware.md).
    pub const FAST: Self = Self {
        clock_hz: 400_000,
        hd_sta_ns: 600,
        su_sta_ns: 600,
        su_sto_ns: 600,
        buf_ns: 1_300,
    };
    /// Fast-mode Plus, 1 MHz.
    pub const FAST_PLUS: Self = Self {
        clock_hz: 1_000_000,
        hd_sta_ns: 260,
        su_sta_ns: 260,
        su_sto_ns: 260,
        buf_ns: 500,
    };
}

impl Default for Um10204Timing {
    fn default() -> Self {
        Self::FAST
    }
}

impl WireTiming for Um10204Timing {
    fn clock_hz(&self) -> u32 {
        self.clock_hz
    }

    fn transaction_ns(&self, shape: &TxShape<'_>) -> u64 {
        if shape.segments.is_empty() {
            return 0;
        }
        let bit_ns = 1_000_000_000u64 / u64::from(self.clock_hz.max(1));
        let mut ns = 0u64;
        for (i, seg) in shape.segments.iter().enumerate() {
            // START (first) or repeated START (set-up + hold) before the address.
            ns += u64::from(self.hd_sta_ns);
            if i > 0 {
                ns += u64::from(self.su_sta_ns);
            }
            let bytes = 1 + seg.data_bytes as u64;
            ns += bytes * 9 * bit_ns;
        }
        ns + u64::from(self.su_sto_ns) + u64::from(self.buf_ns)
    }
}

/// The protocol crate's timing model (`navi_protocol::timing::BusTiming`),
/// the one the master core budgets with: the bus uses it so emulated wire
/// time and the master's own estimate agree.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProtocolTiming(pub navi_protocol::timing::BusTiming);

impl WireTiming for ProtocolTiming {
    fn clock_hz(&self) -> u32 {
        self.0.clock_hz()
    }

    fn transaction_ns(&self, shape: &TxShape<'_>) -> u64 {
        use navi_protocol::timing::Transaction;
        let t = &self.0;
        match shape.segments {
            [] => 0,
            [s] if !s.read => t.transaction_time_ns(&Transaction::write(s.data_bytes)),
            [s] => t.transaction_time_ns(&Transaction::read(s.data_bytes)),
            [w, r] if !w.read && r.read => {
                t.transaction_time_ns(&Transaction::write_read(w.data_bytes, r.data_bytes))
            }
            // Shapes the protocol never uses (read-then-write, several
            // repeated STARTs): first segment as a plain transaction, each
            // further one as repeated START + address + data.
            [first, rest @ ..] => {
                let base = if first.read {
                    Transaction::read(first.data_bytes)
                } else {
                    Transaction::write(first.data_bytes)
                };
                rest.iter().fold(t.transaction_time_ns(&base), |acc, s| {
                    acc + u64::from(t.t_su_sta_ns())
                        + u64::from(t.t_hd_sta_ns())
                        + t.clock_periods_ns((1 + s.data_bytes as u64) * 9)
                })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn four_byte_write_at_400k_matches_hand_count() {
        // START 600 + 5 bytes * 9 bits * 2500 ns + STOP 600 + tBUF 1300.
        let segs = [Segment {
            read: false,
            data_bytes: 4,
        }];
        let ns = Um10204Timing::FAST.transaction_ns(&TxShape { segments: &segs });
        assert_eq!(ns, 600 + 5 * 9 * 2500 + 600 + 1300);
    }

    #[test]
    fn repeated_start_costs_setup_plus_hold() {
        let one = [Segment {
            read: false,
            data_bytes: 1,
        }];
        let two = [
            Segment {
                read: false,
                data_bytes: 1,
            },
            Segment {
                read: true,
                data_bytes: 0,
            },
        ];
        let t = Um10204Timing::FAST;
        let a = t.transaction_ns(&TxShape { segments: &one });
        let b = t.transaction_ns(&TxShape { segments: &two });
        assert_eq!(b - a, 600 + 600 + 9 * 2500);
    }

    #[test]
    fn protocol_model_agrees_with_the_um10204_model() {
        let p = ProtocolTiming(navi_protocol::timing::BusTiming::FAST);
        let shapes: [&[Segment]; 4] = [
            &[Segment {
                read: false,
                data_bytes: 3,
            }],
            &[Segment {
                read: true,
                data_bytes: 4,
            }],
            &[
                Segment {
                    read: false,
                    data_bytes: 1,
                },
                Segment {
                    read: true,
                    data_bytes: 4,
                },
            ],
            &[
                Segment {
                    read: true,
                    data_bytes: 1,
                },
                Segment {
                    read: false,
                    data_bytes: 2,
                },
            ],
        ];
        for segs in shapes {
            let shape = TxShape { segments: segs };
            assert_eq!(
                p.transaction_ns(&shape),
                Um10204Timing::FAST.transaction_ns(&shape),
                "{segs:?}"
            );
        }
        assert_eq!(p.clock_hz(), 400_000);
    }

    #[test]
    fn empty_shape_takes_no_time() {
        assert_eq!(
            Um10204Timing::FAST.transaction_ns(&TxShape { segments: &[] }),
            0
        );
    }
}
