//! The USB identity of the chain master: the host's auto-detect matches on
//! these, so they live here once and the README quotes them.

/// pid.codes, the open-source hardware vendor id.
pub const USB_VID: u16 = 0x1209;
/// pid.codes test PID (0x0001..=0x0010 are reserved for testing); the
/// product string below tells Navi masters apart from other test devices.
pub const USB_PID: u16 = 0x0001;
pub const USB_MANUFACTURER: &str = "Navi-Robot project";
pub const USB_PRODUCT: &str = "Navi-Robot chain master";
pub const USB_SERIAL: &str = "navi-master";
