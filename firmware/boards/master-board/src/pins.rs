//! The master board's pin map: the one place to change when the PCB
//! changes (the joint's is `joint-board/src/pins.rs`).
//!
//! | Master function                  | Pin        | Peripheral / mode                           |
//! |----------------------------------|------------|---------------------------------------------|
//! | Chain I2C SCL                    | PB6        | I2C1 (AF4), controller, open drain          |
//! | Chain I2C SDA                    | PB7        | I2C1 (AF4), controller, open drain          |
//! | USB D-                           | PA11       | OTG_FS, full speed, no VBUS sensing         |
//! | USB D+                           | PA12       | OTG_FS                                      |
//! | E-stop contact (NC to GND)       | PB0        | GPIO in, pull-up: open circuit = pressed    |
//! | SWD (probe-rs)                   | PA13, PA14 | reserved                                    |
//!
//! During a bus recovery (boot, or a stuck bus) PB6/PB7 are briefly
//! open-drain GPIOs ([`crate::bus_recovery`]). The chain's pull-ups are
//! external (on the master PCB, 2.2 kOhm for 400 kHz). The E-stop pin's
//! internal pull-up (about 40 kOhm) is enough for a short cable; a long one
//! wants an external 4.7 kOhm pull-up and an RC filter at the pin. PA0 (the
//! Black Pill's KEY button to GND) is left alone: a button that pulls low
//! would read as "contact closed".
//!
//! The `embassy_stm32::Peripherals` fields used in `main.rs` must match
//! this table; the raw register code uses the numbers below.

/// Port B pin numbers of I2C1 (bus recovery's raw GPIO access).
pub const SCL_PIN: usize = 6;
pub const SDA_PIN: usize = 7;
