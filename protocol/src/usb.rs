//! USB identity of the chain master: the master image announces it and the
//! host's auto-detect looks for it. One definition for both.

/// pid.codes vendor id (open-source hardware).
pub const MASTER_USB_VID: u16 = 0x1209;
/// Product id: pid.codes test range; replace with an allocated id before a release.
pub const MASTER_USB_PID: u16 = 0x0001;
/// USB product string.
pub const MASTER_PRODUCT: &str = "Navi-Robot chain master";
/// USB manufacturer string.
pub const MASTER_MANUFACTURER: &str = "Navi-Robot project";
