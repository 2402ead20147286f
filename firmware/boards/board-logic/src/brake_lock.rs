//! Lock the brake by current threshold, as a bounded loop: the panic path of
//! the joint image (the core's brake state machine may be unreachable then).
//!
//! Drive the brake motor forward; ignore the inrush for the blanking time;
//! stop when the current reaches the lock threshold (locked), or the
//! over-current limit (cut at once), or when the lock timeout runs out. The
//! motor is always off on return: the brake is self-locking (hardware.md).

/// What the loop needs from the hardware.
pub trait LockHw {
    /// Brake motor forward (towards locked) on, or off (coast).
    fn drive_lock(&mut self, on: bool);
    /// Waits about one millisecond (a busy loop on the panic path).
    fn wait_1ms(&mut self);
    /// The brake motor's current; `None` if no reading could be taken.
    fn current_ma(&mut self) -> Option<u16>;
}

/// Thresholds and times of one lock attempt (from the joint's config).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct LockParams {
    /// Current that means "shoes on the drum"; 0 = unknown (timeout only).
    pub threshold_ma: u16,
    /// Current that means a fault; 0 = no limit.
    pub over_current_ma: u16,
    /// Inrush window after switching on, in which readings are ignored.
    pub blanking_ms: u16,
    /// Give up after this long.
    pub lock_timeout_ms: u16,
}

/// How a lock attempt ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum LockOutcome {
    /// Current reached the threshold after `after_ms`: locked.
    Locked { after_ms: u16, current_ma: u16 },
    /// Current reached the over-current limit: motor cut at once.
    OverCurrent { after_ms: u16, current_ma: u16 },
    /// No threshold within the timeout (or none known, or no readings).
    Timeout { after_ms: u16 },
}

/// Runs one lock attempt; the motor is off when this returns.
pub fn lock_brake(p: &LockParams, hw: &mut impl LockHw) -> LockOutcome {
    hw.drive_lock(true);
    let mut outcome = LockOutcome::Timeout {
        after_ms: p.lock_timeout_ms,
    };
    let mut ms: u16 = 0;
    while ms < p.lock_timeout_ms {
        hw.wait_1ms();
        ms += 1;
        if ms <= p.blanking_ms {
            continue; // inrush spike: not a lock
        }
        let Some(current_ma) = hw.current_ma() else {
            continue; // no reading: the timeout still ends the attempt
        };
        if p.over_current_ma > 0 && current_ma >= p.over_current_ma {
            outcome = LockOutcome::OverCurrent {
                after_ms: ms,
                current_ma,
            };
            break;
        }
        if p.threshold_ma > 0 && current_ma >= p.threshold_ma {
            outcome = LockOutcome::Locked {
                after_ms: ms,
                current_ma,
            };
            break;
        }
    }
    hw.drive_lock(false);
    outcome
}

/// What the whole panic-path sequence needs besides the brake: the
/// stepper driver's enable and the other outputs.
pub trait SafeStopHw: LockHw {
    /// STEP low (no more steps), clutch motor off, brake motor off. The
    /// stepper driver's enable is left as it is.
    fn park_outputs(&mut self);
    /// Stepper driver on (holding torque at the standstill current, no
    /// steps) or off (no torque).
    fn stepper_enable(&mut self, on: bool);
}

/// How the panic-path sequence ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct SafeStopOutcome {
    /// The brake lock attempt.
    pub lock: LockOutcome,
    /// Whether the stepper held the joint while the brake locked (it was
    /// enabled when the fault hit).
    pub held_torque: bool,
}

/// The panic path's stop, in the order the core's own fault policy uses:
/// stop stepping, keep the stepper holding (if it was enabled: a joint
/// under load must not drop during the ~200 ms the brake shoes travel),
/// lock the brake by current threshold (bounded by the lock timeout), and
/// only then take the torque off. A stepper that was off stays off: the
/// fault path never energises a motor that was not already holding.
///
/// The stepper is disabled after the attempt whatever its outcome: a
/// halted MCU cannot supervise a holding motor (no encoder check, no
/// thermal limit), so the hold is bounded by `lock_timeout_ms`.
pub fn safe_stop(
    p: &LockParams,
    stepper_was_enabled: bool,
    hw: &mut impl SafeStopHw,
) -> SafeStopOutcome {
    hw.park_outputs();
    hw.stepper_enable(stepper_was_enabled);
    let lock = lock_brake(p, hw);
    hw.stepper_enable(false);
    SafeStopOutcome {
        lock,
        held_torque: stepper_was_enabled,
    }
}

#[cfg(test)]
mod tests {
    extern crate std;

    use super::*;

    /// Current as a function of milliseconds since switch-on; records the
    /// drive so tests can check the motor ends off.
    struct Fake<F: FnMut(u16) -> Option<u16>> {
        ms: u16,
        driving: bool,
        drive_changes: u8,
        reads: u16,
        current: F,
    }

    impl<F: FnMut(u16) -> Option<u16>> LockHw for Fake<F> {
        fn drive_lock(&mut self, on: bool) {
            self.driving = on;
            self.drive_changes += 1;
        }
        fn wait_1ms(&mut self) {
            assert!(self.driving, "waiting with the motor off");
            self.ms += 1;
        }
        fn current_ma(&mut self) -> Option<u16> {
            self.reads += 1;
            (self.current)(self.ms)
        }
    }

    fn fake<F: FnMut(u16) -> Option<u16>>(current: F) -> Fake<F> {
        Fake {
            ms: 0,
            driving: false,
            drive_changes: 0,
            reads: 0,
            current,
        }
    }

    const P: LockParams = LockParams {
        threshold_ma: 800,
        over_current_ma: 2_000,
        blanking_ms: 30,
        lock_timeout_ms: 1_500,
    };

    #[test]
    fn inrush_inside_blanking_is_not_a_lock() {
        // 3 A inrush for 20 ms, running 300 mA, shoes meet the drum at 200 ms.
        let mut hw = fake(|ms| {
            Some(if ms <= 20 {
                3_000
            } else if ms < 200 {
                300
            } else {
                950
            })
        });
        let out = lock_brake(&P, &mut hw);
        assert_eq!(
            out,
            LockOutcome::Locked {
                after_ms: 200,
                current_ma: 950
            }
        );
        assert!(!hw.driving);
        assert_eq!(hw.drive_changes, 2);
        // No reading is taken inside the blanking window.
        assert_eq!(hw.reads, 200 - 30);
    }

    #[test]
    fn over_current_after_blanking_cuts_at_once() {
        let mut hw = fake(|ms| Some(if ms < 50 { 300 } else { 2_500 }));
        assert_eq!(
            lock_brake(&P, &mut hw),
            LockOutcome::OverCurrent {
                after_ms: 50,
                current_ma: 2_500
            }
        );
        assert!(!hw.driving);
    }

    #[test]
    fn no_threshold_reached_times_out_with_motor_off() {
        let mut hw = fake(|_| Some(300));
        assert_eq!(
            lock_brake(&P, &mut hw),
            LockOutcome::Timeout { after_ms: 1_500 }
        );
        assert_eq!(hw.ms, 1_500);
        assert!(!hw.driving);
    }

    #[test]
    fn missing_readings_and_unknown_threshold_fall_back_on_the_timeout() {
        let mut hw = fake(|_| None);
        assert_eq!(
            lock_brake(&P, &mut hw),
            LockOutcome::Timeout { after_ms: 1_500 }
        );
        let unknown = LockParams {
            threshold_ma: 0,
            over_current_ma: 0,
            ..P
        };
        let mut hw = fake(|_| Some(5_000));
        assert_eq!(
            lock_brake(&unknown, &mut hw),
            LockOutcome::Timeout { after_ms: 1_500 }
        );
        assert!(!hw.driving);
    }

    #[test]
    fn zero_timeout_still_switches_the_motor_off() {
        let zero = LockParams {
            lock_timeout_ms: 0,
            ..P
        };
        let mut hw = fake(|_| Some(5_000));
        assert_eq!(
            lock_brake(&zero, &mut hw),
            LockOutcome::Timeout { after_ms: 0 }
        );
        assert!(!hw.driving);
        assert_eq!(hw.drive_changes, 2);
    }

    /// Everything the panic path does, in order, with the brake current
    /// following the time since the lock drive came on.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    enum Ev {
        Park,
        Enable(bool),
        Drive(bool),
        Wait { enabled: bool },
    }

    struct Joint {
        log: std::vec::Vec<Ev>,
        enabled: bool,
        ms: u16,
        lock_at_ms: u16,
    }

    impl LockHw for Joint {
        fn drive_lock(&mut self, on: bool) {
            self.log.push(Ev::Drive(on));
        }
        fn wait_1ms(&mut self) {
            self.ms += 1;
            self.log.push(Ev::Wait {
                enabled: self.enabled,
            });
        }
        fn current_ma(&mut self) -> Option<u16> {
            Some(if self.ms >= self.lock_at_ms { 900 } else { 300 })
        }
    }

    impl SafeStopHw for Joint {
        fn park_outputs(&mut self) {
            self.log.push(Ev::Park);
        }
        fn stepper_enable(&mut self, on: bool) {
            self.enabled = on;
            self.log.push(Ev::Enable(on));
        }
    }

    fn joint(enabled: bool, lock_at_ms: u16) -> Joint {
        Joint {
            log: std::vec::Vec::new(),
            enabled,
            ms: 0,
            lock_at_ms,
        }
    }

    #[test]
    fn panic_path_holds_torque_until_the_brake_is_locked() {
        // Issue 10 #4: the stepper keeps holding (no steps) through the
        // ~200 ms of shoe travel, and is switched off only after the lock.
        let mut hw = joint(true, 200);
        let out = safe_stop(&P, true, &mut hw);
        assert_eq!(
            out,
            SafeStopOutcome {
                lock: LockOutcome::Locked {
                    after_ms: 200,
                    current_ma: 900
                },
                held_torque: true,
            }
        );
        assert_eq!(hw.log.first(), Some(&Ev::Park));
        let waits: std::vec::Vec<_> = hw
            .log
            .iter()
            .filter(|e| matches!(e, Ev::Wait { .. }))
            .collect();
        assert_eq!(waits.len(), 200);
        assert!(
            waits.iter().all(|e| **e == Ev::Wait { enabled: true }),
            "torque dropped while the brake was still travelling"
        );
        // Motor off first, then the torque: the brake holds by itself.
        assert_eq!(
            hw.log.get(hw.log.len() - 2..),
            Some(&[Ev::Drive(false), Ev::Enable(false)][..])
        );
        assert!(!hw.enabled);
    }

    #[test]
    fn panic_path_hold_is_bounded_by_the_lock_timeout() {
        // The brake never reaches its threshold: the stepper holds for the
        // lock timeout, no longer, then goes off.
        let mut hw = joint(true, u16::MAX);
        let out = safe_stop(&P, true, &mut hw);
        assert_eq!(out.lock, LockOutcome::Timeout { after_ms: 1_500 });
        assert_eq!(hw.ms, 1_500);
        assert!(!hw.enabled);
        assert_eq!(hw.log.last(), Some(&Ev::Enable(false)));
    }

    #[test]
    fn panic_path_never_enables_a_stepper_that_was_off() {
        let mut hw = joint(false, 120);
        let out = safe_stop(&P, false, &mut hw);
        assert!(!out.held_torque);
        assert!(!hw.log.contains(&Ev::Enable(true)));
        assert!(hw
            .log
            .iter()
            .filter(|e| matches!(e, Ev::Wait { .. }))
            .all(|e| *e == Ev::Wait { enabled: false }));
    }
}
