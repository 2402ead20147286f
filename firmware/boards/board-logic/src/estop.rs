//! The master board's hardware E-stop input: a normally-closed contact
//! from the pin to GND, with a pull-up. Closed (not pressed) reads low;
//! pressed, a broken wire or an unplugged button open the circuit and the
//! pull-up reads high. Fail-safe: every wiring fault reads as pressed.
//!
//! The level goes to the master core raw, sampled every master poll
//! (`Master::set_estop_input(pressed, now_us)`); any filtering is the
//! core's.

/// Whether the E-stop counts as pressed, from the pin's input level.
pub const fn pressed_from_level(pin_high: bool) -> bool {
    // Open circuit (pull-up wins) = pressed; contact closed to GND = released.
    pin_high
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn open_circuit_is_pressed_and_closed_contact_is_released() {
        assert!(pressed_from_level(true));
        assert!(!pressed_from_level(false));
    }
}
