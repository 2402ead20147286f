//! OpenIGTLink for the navigation software (3D Slicer's OpenIGTLinkIF, PLUS):
//! [`codec`] is the wire format (headers v1/v2, CRC-64, the message bodies),
//! [`bridge`] is `navi igtl serve`, which streams the needle pose and joint
//! angles from the arm server and takes entry/target points, plans, and
//! executes a named plan through the arm server's motion lease.
//! Conventions and the command set: `host/docs/IGTL.md`.

pub mod bridge;
pub mod codec;

pub use codec::{
    status_code, Content, Header, IgtlError, Image, Message, MetaEntry, PointElement, Position,
    QueryKind, Status, StringMsg, Transform, HEADER_SIZE, MAX_BODY_SIZE,
};
