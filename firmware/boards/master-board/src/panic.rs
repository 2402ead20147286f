//! The master's panic handler: log where, then halt (a debugger sees the
//! fault). The master drives no actuator itself; once it stops talking, every
//! joint's watchdog (no valid frame within its configured time) stops the
//! joint and locks its brake.
//!
//! Only the location is logged, not the message: formatting the message
//! pulls in `core::fmt` (about 3 KiB), and flash is this image's tight
//! budget.

#[panic_handler]
fn panic(info: &core::panic::PanicInfo) -> ! {
    cortex_m::interrupt::disable();
    match info.location() {
        Some(at) => defmt::error!("panic at {=str}:{=u32}", at.file(), at.line()),
        None => defmt::error!("panic"),
    }
    cortex_m::asm::udf()
}
