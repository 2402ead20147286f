//! DICOM in and out for CT series: [`load`] reads a folder of CT Image
//! Storage files into one [`Volume`](crate::Volume) (checking that the slices
//! form a regular grid), [`write`] writes a volume back as a standard series
//! (phantoms, tests), [`receive`] is the C-STORE SCP that takes a series sent
//! over the network by a scanner or PACS. Built on dicom-rs 0.10.
//!
//! Transfer syntaxes decoded by this build ([`decodable_transfer_syntaxes`]):
//! implicit and explicit VR little endian, explicit VR big endian, deflated
//! explicit VR little endian, RLE lossless, JPEG baseline/extended/lossless
//! (processes 1, 2/4, 14, 14 SV1), and with the default feature `jpeg2000`
//! JPEG 2000 (lossless and lossy, through the pure-Rust openjp2). JPEG-LS,
//! JPEG XL, HTJ2K, JPIP and the video syntaxes are refused with their name.

pub mod bounds;
pub mod error;
pub mod info;
pub mod load;
pub mod receive;
pub mod write;

pub use error::{DicomError, SeriesSummary};
pub use info::{folder_info, FolderInfo};
pub use load::{load_series, load_series_report, scan_folder, FolderScan, LoadedSeries};
pub use write::{write_series, SeriesMeta};

/// CT Image Storage SOP class.
pub const CT_IMAGE_STORAGE: &str = "1.2.840.10008.5.1.4.1.1.2";
/// Enhanced CT Image Storage SOP class (multi-frame; refused by the loader).
pub const ENHANCED_CT_IMAGE_STORAGE: &str = "1.2.840.10008.5.1.4.1.1.2.1";
/// Verification SOP class (C-ECHO).
pub const VERIFICATION: &str = "1.2.840.10008.1.1";
/// Explicit VR Little Endian, the writer's transfer syntax.
pub const EXPLICIT_VR_LITTLE_ENDIAN: &str = "1.2.840.10008.1.2.1";

/// `(uid, name)` of every transfer syntax whose data set and pixel data this
/// build decodes, sorted by UID.
pub fn decodable_transfer_syntaxes() -> Vec<(&'static str, &'static str)> {
    let mut v: Vec<_> = dicom_transfer_syntax_registry::TransferSyntaxRegistry
        .iter()
        .filter(|ts| decodes(ts))
        .map(|ts| (ts.uid(), ts.name()))
        .collect();
    v.sort();
    v.dedup();
    v
}

/// JPIP syntaxes: the pixel data are referenced (elsewhere), not in the file.
const JPIP_REFERENCED: [&str; 4] = [
    "1.2.840.10008.1.2.4.94",
    "1.2.840.10008.1.2.4.95",
    "1.2.840.10008.1.2.4.204",
    "1.2.840.10008.1.2.4.205",
];

/// Whether this build decodes both the data set and the pixel data of `ts`.
pub(crate) fn decodes(ts: &dicom_encoding::TransferSyntax) -> bool {
    ts.can_decode_all() && !JPIP_REFERENCED.contains(&ts.uid())
}
