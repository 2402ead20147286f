//! The joint's hardware behind the core's traits: concrete embassy-stm32
//! types for the encoder SPI device, the stepper pins, the H-bridges and the
//! current-sense ADC.

use core::convert::Infallible;

use embassy_stm32::adc::{Adc, AnyAdcChannel, SampleTime};
use embassy_stm32::gpio::Output;
use embassy_stm32::mode::Blocking;
use embassy_stm32::peripherals::ADC1;
use embassy_stm32::spi::{self, Spi};
use embassy_time::Delay;
use embedded_hal_bus::spi::ExclusiveDevice;
use navi_joint::brake::{BrakeUnit, CurrentSense, PinHBridge};

use crate::pins;

/// The encoder on SPI1 with its chip select (PA4).
pub type EncoderSpi =
    ExclusiveDevice<Spi<'static, Blocking, spi::mode::Master>, Output<'static>, Delay>;
/// One push-pull GPIO output.
pub type Pin = Output<'static>;
/// One brake motor's H-bridge (IN1 = lock, IN2 = release).
pub type Bridge = PinHBridge<Pin, Pin>;

/// ADC1 reading the two shunt amplifiers.
pub struct AdcCurrentSense {
    adc: Adc<'static, ADC1>,
    clutch: AnyAdcChannel<'static, ADC1>,
    brake: AnyAdcChannel<'static, ADC1>,
}

/// Sample time per conversion: 56 cycles at the 24 MHz ADC clock (2.3 us)
/// suits a low-impedance amplifier output.
const CURRENT_SAMPLE_TIME: SampleTime = SampleTime::CYCLES56;

impl AdcCurrentSense {
    pub fn new(
        adc: Adc<'static, ADC1>,
        clutch: AnyAdcChannel<'static, ADC1>,
        brake: AnyAdcChannel<'static, ADC1>,
    ) -> Self {
        AdcCurrentSense { adc, clutch, brake }
    }
}

impl CurrentSense for AdcCurrentSense {
    type Error = Infallible;

    fn read_ma(&mut self, unit: BrakeUnit) -> Result<u16, Infallible> {
        let channel = match unit {
            BrakeUnit::Clutch => &mut self.clutch,
            BrakeUnit::Brake => &mut self.brake,
        };
        let raw = self.adc.blocking_read(channel, CURRENT_SAMPLE_TIME);
        Ok(pins::adc_counts_to_ma(raw))
    }
}

/// An output whose electrical level is the inverse of its logical one: the
/// core drives "enable" high = enabled, the stepper driver's nENABLE input
/// is active low.
pub struct ActiveLow<P>(pub P);

impl<P: embedded_hal::digital::ErrorType> embedded_hal::digital::ErrorType for ActiveLow<P> {
    type Error = P::Error;
}

impl<P: embedded_hal::digital::OutputPin> embedded_hal::digital::OutputPin for ActiveLow<P> {
    fn set_low(&mut self) -> Result<(), Self::Error> {
        self.0.set_high()
    }
    fn set_high(&mut self) -> Result<(), Self::Error> {
        self.0.set_low()
    }
}

/// The joint core on this board's hardware.
pub type Joint = navi_joint::controller::JointController<
    EncoderSpi,
    navi_joint::ramp::step::SharedStep,
    Pin,
    ActiveLow<Pin>,
    Bridge,
    AdcCurrentSense,
>;
