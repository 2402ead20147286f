//! The joint board's pin map and build-time identity: the one place to
//! change when the PCB changes.
//!
//! Board: STM32F411CEU6 (UFQFPN48, "Black Pill" class, 25 MHz crystal).
//!
//! | Function                      | Pin  | Peripheral / mode                      |
//! |-------------------------------|------|----------------------------------------|
//! | Chain I2C SCL                 | PB6  | I2C1 (AF4), target, open drain         |
//! | Chain I2C SDA                 | PB7  | I2C1 (AF4), target, open drain         |
//! | Encoder SCK                   | PA5  | SPI1 (AF5), mode 1, 3 MHz              |
//! | Encoder MISO (data)           | PA6  | SPI1 (AF5)                             |
//! | Encoder MOSI (unused, idle)   | PA7  | SPI1 (AF5)                             |
//! | Encoder CS (active low)       | PA4  | GPIO out                               |
//! | Stepper STEP                  | PB12 | GPIO out, pulsed from the TIM2 ISR     |
//! | Stepper DIR                   | PB13 | GPIO out                               |
//! | Stepper nENABLE (active low)  | PB14 | GPIO out; needs a pull-up on the PCB   |
//! | Clutch H-bridge IN1 (lock)    | PB4  | GPIO out                               |
//! | Clutch H-bridge IN2 (release) | PB5  | GPIO out                               |
//! | Brake H-bridge IN1 (lock)     | PB8  | GPIO out                               |
//! | Brake H-bridge IN2 (release)  | PB9  | GPIO out                               |
//! | Clutch motor current          | PA1  | ADC1_IN1 (shunt amplifier output)      |
//! | Brake motor current           | PA2  | ADC1_IN2 (shunt amplifier output)      |
//! | Status LED (active low)       | PC13 | GPIO out, 1 Hz blink while polling     |
//! | SWD (probe-rs)                | PA13, PA14 | reserved                         |
//!
//! Timers: TIM5 is embassy-time's driver (1 MHz ticks, the `now` every core
//! call gets); TIM2 is the step tick at `navi_joint::config::STEP_TICK_HZ`.
//!
//! The stepper driver's enable input is active low (DRV8825 nENBL, TMC2209
//! EN): a pull-up on the PCB keeps the driver off while the MCU is in reset
//! or its pins are still inputs, so a reset is a safe state too.
//!
//! The `embassy_stm32::Peripherals` fields used in `main.rs` must match this
//! table; the raw register writes of the panic path (`safe_state.rs`) use the
//! `*_PIN` numbers below.

/// The joint's position in the chain (0..=5), from `NAVI_JOINT_INDEX` at
/// build time (checked by build.rs; default 0).
pub const JOINT_INDEX: u8 = parse_index(env!("NAVI_JOINT_INDEX"));

/// Port B pin numbers used by the panic path's raw register writes.
pub const STEP_PIN: usize = 12;
pub const NENABLE_PIN: usize = 14;
pub const CLUTCH_LOCK_PIN: usize = 4;
pub const CLUTCH_RELEASE_PIN: usize = 5;
pub const BRAKE_LOCK_PIN: usize = 8;
pub const BRAKE_RELEASE_PIN: usize = 9;
/// ADC1 channel of the brake motor's current (PA2).
pub const BRAKE_CURRENT_ADC_CHANNEL: u8 = 2;

/// Current sense: shunt 0.1 ohm, amplifier gain 10, so 1 V per A; ADC full
/// scale 3.3 V at 12 bits. mA = raw * 3300 / 4095.
pub const CURRENT_FULL_SCALE_MA: u32 = 3_300;
pub const ADC_FULL_SCALE_COUNTS: u32 = 4_095;

/// Converts a 12-bit ADC reading of a shunt amplifier to mA.
pub const fn adc_counts_to_ma(raw: u16) -> u16 {
    let ma = raw as u32 * CURRENT_FULL_SCALE_MA / ADC_FULL_SCALE_COUNTS;
    if ma > u16::MAX as u32 {
        u16::MAX
    } else {
        ma as u16
    }
}

/// Encoder SPI clock: 96 MHz APB2 / 32. Fast on purpose: `poll` reads the
/// encoder inside the critical section the step tick also needs, so a
/// 3-byte read at 3 MHz (8 us) holds the 10 us step tick off for less than
/// one period. Lower it here if the encoder cannot keep up.
pub const ENCODER_SPI_HZ: u32 = 3_000_000;

const fn parse_index(s: &str) -> u8 {
    let b = s.as_bytes();
    // build.rs already validated the value; a bad one stops the build here.
    assert!(
        b.len() == 1 && b[0] >= b'0' && b[0] <= b'5',
        "NAVI_JOINT_INDEX must be 0..=5"
    );
    b[0] - b'0'
}
