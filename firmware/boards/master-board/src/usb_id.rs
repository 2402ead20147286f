//! The USB identity of the chain master. VID, PID, manufacturer and product
//! come from `navi_protocol::usb`, the one definition the host's auto-detect
//! matches on too; only the serial string is the image's own.

use navi_protocol::usb;

/// pid.codes, the open-source hardware vendor id.
pub const USB_VID: u16 = usb::MASTER_USB_VID;
/// pid.codes test PID (0x0001..=0x0010 are reserved for testing); the
/// product string tells Navi masters apart from other test devices.
pub const USB_PID: u16 = usb::MASTER_USB_PID;
pub const USB_MANUFACTURER: &str = usb::MASTER_MANUFACTURER;
pub const USB_PRODUCT: &str = usb::MASTER_PRODUCT;
pub const USB_SERIAL: &str = "navi-master";
