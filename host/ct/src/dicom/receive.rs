//! The C-STORE SCP: receives a CT series sent over the network ("scans are
//! transferred ... using the DICOM protocol") and writes every instance as a
//! DICOM file with its meta header into the output folder.
//!
//! Built on dicom-ul's synchronous server association. It accepts CT Image
//! Storage and Verification (C-ECHO) in the transfer syntaxes the loader
//! decodes; other SOP classes are rejected at negotiation (abstract syntax
//! not supported), and a C-STORE of another SOP class on an accepted
//! context is answered with status 0x0122 (SOP class not supported).
//! One association is served at a time; every read has a timeout, PDUs
//! and instances have a size bound, and a peer that sends garbage or
//! aborts only ends its own association.

use std::io::Cursor;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use dicom_core::{DataElement, PrimitiveValue, Tag, VR};
use dicom_dictionary_std::tags;
use dicom_encoding::transfer_syntax::TransferSyntaxIndex;
use dicom_object::{FileMetaTableBuilder, InMemDicomObject};
use dicom_transfer_syntax_registry::{entries, TransferSyntaxRegistry};
use dicom_ul::association::server::ServerAssociationOptions;
use dicom_ul::association::Association;
use dicom_ul::pdu::{PDataValue, PDataValueType, Pdu};

use super::bounds::{check_dataset, Encoding};
use super::error::DicomError;
use super::{decodable_transfer_syntaxes, CT_IMAGE_STORAGE, VERIFICATION};

/// DIMSE status: success.
pub const STATUS_SUCCESS: u16 = 0x0000;
/// DIMSE status: refused, SOP class not supported.
pub const STATUS_SOP_CLASS_NOT_SUPPORTED: u16 = 0x0122;
/// DIMSE status: refused, out of resources (the file could not be written).
pub const STATUS_OUT_OF_RESOURCES: u16 = 0xA700;
/// DIMSE status: error, data set does not match SOP class.
pub const STATUS_DATASET_MISMATCH: u16 = 0xA900;
/// DIMSE status: error, cannot understand (the data set does not parse).
pub const STATUS_CANNOT_UNDERSTAND: u16 = 0xC000;

/// Settings of the receiver.
#[derive(Debug, Clone, PartialEq)]
pub struct ReceiveConfig {
    /// Our AE title; associations called for another title are rejected.
    pub ae_title: String,
    /// Address to listen on (port 0: any free port, see [`Receiver::local_addr`]).
    pub listen: SocketAddr,
    /// Folder the instances are written to (created if missing).
    pub out_dir: PathBuf,
    /// Largest PDU we accept (announced in negotiation, enforced on receive).
    pub max_pdu_bytes: u32,
    /// Largest instance (data set) we buffer.
    pub max_instance_bytes: usize,
    /// Longest silence of a peer inside an association.
    pub timeout: Duration,
    /// Stop after this many stored instances (`None`: until stopped).
    pub count: Option<usize>,
}

impl ReceiveConfig {
    /// The defaults: 64 KiB PDUs, 256 MiB instances, 30 s timeout.
    pub fn new(ae_title: &str, listen: SocketAddr, out_dir: &Path) -> Self {
        Self {
            ae_title: ae_title.to_string(),
            listen,
            out_dir: out_dir.to_path_buf(),
            max_pdu_bytes: 65_536,
            max_instance_bytes: 256 << 20,
            timeout: Duration::from_secs(30),
            count: None,
        }
    }
}

/// One instance written to disk.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StoredInstance {
    pub path: PathBuf,
    pub sop_instance_uid: String,
    pub series_uid: String,
    pub transfer_syntax: String,
}

/// The negotiation result of one proposed presentation context.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ContextResult {
    pub id: u8,
    pub abstract_syntax: String,
    pub transfer_syntax: String,
    /// `Acceptance`, `AbstractSyntaxNotSupported`, `TransferSyntaxesNotSupported`, ...
    pub result: String,
}

/// What happened in one association.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize)]
pub struct AssociationSummary {
    pub peer: String,
    pub calling_ae: String,
    /// Every proposed presentation context and its result.
    pub contexts: Vec<ContextResult>,
    pub stored: Vec<StoredInstance>,
    /// C-STORE requests answered with a failure status.
    pub refused: usize,
    pub echoes: usize,
    /// How it ended: "released", "aborted by peer", or the error.
    pub ended: String,
}

impl AssociationSummary {
    /// `(series UID, instances)` of what arrived, in order of first arrival.
    pub fn series_counts(&self) -> Vec<(String, usize)> {
        let mut v: Vec<(String, usize)> = Vec::new();
        for s in &self.stored {
            match v.iter_mut().find(|(u, _)| *u == s.series_uid) {
                Some((_, n)) => *n += 1,
                None => v.push((s.series_uid.clone(), 1)),
            }
        }
        v
    }
}

/// What the receiver reports as it runs.
#[derive(Debug, Clone, PartialEq)]
pub enum ReceiveEvent {
    /// An instance was written.
    Stored(StoredInstance),
    /// A C-STORE was refused with `status`.
    Refused { status: u16, reason: String },
    /// An association could not be established (garbage, wrong AE title,
    /// nothing acceptable proposed).
    Rejected { peer: String, reason: String },
    /// An association ended.
    AssociationEnded(AssociationSummary),
}

/// A bound receiver.
#[derive(Debug)]
pub struct Receiver {
    listener: TcpListener,
    config: ReceiveConfig,
}

impl Receiver {
    /// Binds the listening socket and creates the output folder.
    pub fn bind(config: ReceiveConfig) -> Result<Self, DicomError> {
        if config.ae_title.is_empty()
            || config.ae_title.len() > 16
            || !config
                .ae_title
                .bytes()
                .all(|b| (0x20..0x7f).contains(&b) && b != b'\\')
        {
            return Err(DicomError::BadMeta {
                field: "ae_title",
                reason: format!(
                    "{:?} must be 1..=16 printable ASCII characters",
                    config.ae_title
                ),
            });
        }
        if !(dicom_ul::pdu::MINIMUM_PDU_SIZE..=16 << 20).contains(&config.max_pdu_bytes) {
            return Err(DicomError::BadMeta {
                field: "max_pdu_bytes",
                reason: format!(
                    "{} is outside {}..=16 MiB",
                    config.max_pdu_bytes,
                    dicom_ul::pdu::MINIMUM_PDU_SIZE
                ),
            });
        }
        std::fs::create_dir_all(&config.out_dir).map_err(|e| DicomError::Io {
            path: config.out_dir.clone(),
            reason: e.to_string(),
        })?;
        let listener = TcpListener::bind(config.listen).map_err(|e| DicomError::Network {
            reason: format!("cannot listen on {}: {e}", config.listen),
        })?;
        listener
            .set_nonblocking(true)
            .map_err(|e| DicomError::Network {
                reason: e.to_string(),
            })?;
        Ok(Self { listener, config })
    }

    /// The address actually bound (the port when 0 was asked).
    pub fn local_addr(&self) -> Result<SocketAddr, DicomError> {
        self.listener.local_addr().map_err(|e| DicomError::Network {
            reason: e.to_string(),
        })
    }

    /// Serves associations one after the other until `stop` is raised or
    /// `count` instances are stored; returns every association's summary.
    pub fn run(
        &self,
        stop: &AtomicBool,
        mut on_event: impl FnMut(&ReceiveEvent),
    ) -> Result<Vec<AssociationSummary>, DicomError> {
        let mut summaries = Vec::new();
        let mut stored = 0usize;
        while !stop.load(Ordering::Relaxed) && self.config.count.is_none_or(|n| stored < n) {
            match self.listener.accept() {
                Ok((socket, peer)) => {
                    let summary = self.association(socket, peer, &mut on_event);
                    if let Some(s) = summary {
                        stored += s.stored.len();
                        on_event(&ReceiveEvent::AssociationEnded(s.clone()));
                        summaries.push(s);
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    std::thread::sleep(Duration::from_millis(20));
                }
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => {
                    return Err(DicomError::Network {
                        reason: format!("accept failed: {e}"),
                    })
                }
            }
        }
        Ok(summaries)
    }

    fn association(
        &self,
        socket: TcpStream,
        peer: SocketAddr,
        on_event: &mut impl FnMut(&ReceiveEvent),
    ) -> Option<AssociationSummary> {
        let c = &self.config;
        let setup = socket
            .set_nonblocking(false)
            .and_then(|_| socket.set_read_timeout(Some(c.timeout)))
            .and_then(|_| socket.set_write_timeout(Some(c.timeout)));
        if let Err(e) = setup {
            on_event(&ReceiveEvent::Rejected {
                peer: peer.to_string(),
                reason: e.to_string(),
            });
            return None;
        }
        let mut options = ServerAssociationOptions::new()
            .accept_called_ae_title()
            .ae_title(c.ae_title.as_str())
            .strict(true)
            .max_pdu_length(c.max_pdu_bytes)
            .read_timeout(c.timeout)
            .write_timeout(c.timeout)
            .with_abstract_syntax(CT_IMAGE_STORAGE)
            .with_abstract_syntax(VERIFICATION);
        for (uid, _) in decodable_transfer_syntaxes() {
            options = options.with_transfer_syntax(uid);
        }
        let mut assoc = match options.establish(socket) {
            Ok(a) => a,
            Err(e) => {
                on_event(&ReceiveEvent::Rejected {
                    peer: peer.to_string(),
                    reason: e.to_string(),
                });
                return None;
            }
        };
        let mut summary = AssociationSummary {
            peer: peer.to_string(),
            calling_ae: assoc.peer_ae_title().trim().to_string(),
            ..Default::default()
        };
        let contexts = assoc.presentation_contexts().to_vec();
        summary.contexts = contexts
            .iter()
            .map(|p| ContextResult {
                id: p.id,
                abstract_syntax: p.abstract_syntax.trim_end_matches('\0').to_string(),
                transfer_syntax: p.transfer_syntax.trim_end_matches('\0').to_string(),
                result: format!("{:?}", p.reason),
            })
            .collect();
        let mut command: Vec<u8> = Vec::new();
        let mut data: Vec<u8> = Vec::new();
        let mut pending: Option<StoreRequest> = None;
        loop {
            let pdu = match assoc.receive() {
                Ok(p) => p,
                Err(e) => {
                    summary.ended = format!("connection lost: {e}");
                    break;
                }
            };
            match pdu {
                Pdu::PData { data: values } => {
                    for v in values {
                        let over = match v.value_type {
                            PDataValueType::Command => {
                                command.extend_from_slice(&v.data);
                                command.len() > 1 << 16
                            }
                            PDataValueType::Data => {
                                data.extend_from_slice(&v.data);
                                data.len() > c.max_instance_bytes
                            }
                        };
                        if over {
                            summary.ended = format!(
                                "aborted: message larger than {} bytes",
                                c.max_instance_bytes
                            );
                            let _ = assoc.abort();
                            return Some(summary);
                        }
                        if !v.is_last {
                            continue;
                        }
                        let reply = match v.value_type {
                            PDataValueType::Command => {
                                let cmd = std::mem::take(&mut command);
                                data.clear();
                                match parse_command(&cmd, v.presentation_context_id) {
                                    Ok(Command::Echo { message_id }) => {
                                        summary.echoes += 1;
                                        Some((v.presentation_context_id, echo_response(message_id)))
                                    }
                                    Ok(Command::Store(req)) => {
                                        pending = Some(req);
                                        None
                                    }
                                    Err(reason) => {
                                        summary.ended = format!("aborted: {reason}");
                                        let _ = assoc.abort();
                                        return Some(summary);
                                    }
                                }
                            }
                            PDataValueType::Data => {
                                let dataset = std::mem::take(&mut data);
                                let Some(req) = pending.take() else {
                                    summary.ended =
                                        "aborted: data set without a C-STORE request".into();
                                    let _ = assoc.abort();
                                    return Some(summary);
                                };
                                let outcome = self.store(&req, &dataset, &contexts);
                                let status = match outcome {
                                    Ok(s) => {
                                        on_event(&ReceiveEvent::Stored(s.clone()));
                                        summary.stored.push(s);
                                        STATUS_SUCCESS
                                    }
                                    Err((status, reason)) => {
                                        summary.refused += 1;
                                        on_event(&ReceiveEvent::Refused { status, reason });
                                        status
                                    }
                                };
                                Some((req.context_id, store_response(&req, status)))
                            }
                        };
                        if let Some((pc, bytes)) = reply {
                            let msg = Pdu::PData {
                                data: vec![PDataValue {
                                    presentation_context_id: pc,
                                    value_type: PDataValueType::Command,
                                    is_last: true,
                                    data: bytes,
                                }],
                            };
                            if let Err(e) = assoc.send(&msg) {
                                summary.ended = format!("connection lost: {e}");
                                return Some(summary);
                            }
                        }
                    }
                }
                Pdu::ReleaseRQ => {
                    let _ = assoc.send(&Pdu::ReleaseRP);
                    summary.ended = "released".into();
                    break;
                }
                Pdu::AbortRQ { .. } => {
                    summary.ended = "aborted by peer".into();
                    break;
                }
                other => {
                    summary.ended = format!("aborted: unexpected {}", other.short_description());
                    let _ = assoc.abort();
                    return Some(summary);
                }
            }
        }
        Some(summary)
    }

    /// Checks and writes one instance; `Err((status, reason))` is sent back.
    fn store(
        &self,
        req: &StoreRequest,
        dataset: &[u8],
        contexts: &[dicom_ul::pdu::PresentationContextNegotiated],
    ) -> Result<StoredInstance, (u16, String)> {
        let Some(pc) = contexts.iter().find(|p| p.id == req.context_id) else {
            return Err((
                STATUS_SOP_CLASS_NOT_SUPPORTED,
                format!("presentation context {} was not negotiated", req.context_id),
            ));
        };
        let abstract_syntax = pc.abstract_syntax.trim_end_matches('\0');
        if req.sop_class != CT_IMAGE_STORAGE || abstract_syntax != CT_IMAGE_STORAGE {
            return Err((
                STATUS_SOP_CLASS_NOT_SUPPORTED,
                format!(
                    "SOP class {} on context {abstract_syntax} is not CT Image Storage",
                    req.sop_class
                ),
            ));
        }
        let ts_uid = pc.transfer_syntax.trim_end_matches('\0').to_string();
        let Some(ts) = TransferSyntaxRegistry.get(&ts_uid) else {
            return Err((
                STATUS_CANNOT_UNDERSTAND,
                format!("transfer syntax {ts_uid} unknown"),
            ));
        };
        check_dataset(dataset, Encoding::of_transfer_syntax(&ts_uid)).map_err(|e| {
            (
                STATUS_CANNOT_UNDERSTAND,
                format!("data set is malformed: {e}"),
            )
        })?;
        let obj =
            InMemDicomObject::read_dataset_with_ts(Cursor::new(dataset), ts).map_err(|e| {
                (
                    STATUS_CANNOT_UNDERSTAND,
                    format!("data set does not parse: {e}"),
                )
            })?;
        let text = |tag| {
            obj.element_opt(tag)
                .ok()
                .flatten()
                .and_then(|e| {
                    e.to_str()
                        .ok()
                        .map(|s| s.trim_end_matches(['\0', ' ']).to_string())
                })
                .unwrap_or_default()
        };
        let (sop_class, sop_instance, series_uid) = (
            text(tags::SOP_CLASS_UID),
            text(tags::SOP_INSTANCE_UID),
            text(tags::SERIES_INSTANCE_UID),
        );
        if sop_class != req.sop_class || sop_instance != req.sop_instance {
            return Err((
                STATUS_DATASET_MISMATCH,
                format!(
                    "data set is {sop_class} / {sop_instance}, the request said {} / {}",
                    req.sop_class, req.sop_instance
                ),
            ));
        }
        let meta = FileMetaTableBuilder::new()
            .media_storage_sop_class_uid(sop_class.as_str())
            .media_storage_sop_instance_uid(sop_instance.as_str())
            .transfer_syntax(ts_uid.as_str())
            .implementation_version_name("NAVI_CT")
            .build()
            .map_err(|e| (STATUS_CANNOT_UNDERSTAND, e.to_string()))?;
        let path = self.config.out_dir.join(file_name(&sop_instance));
        obj.with_exact_meta(meta)
            .write_to_file(&path)
            .map_err(|e| (STATUS_OUT_OF_RESOURCES, format!("{}: {e}", path.display())))?;
        Ok(StoredInstance {
            path,
            sop_instance_uid: sop_instance,
            series_uid,
            transfer_syntax: ts_uid,
        })
    }
}

/// Binds and runs a receiver (see [`Receiver::run`]).
pub fn serve(
    config: ReceiveConfig,
    stop: &AtomicBool,
    on_event: impl FnMut(&ReceiveEvent),
) -> Result<Vec<AssociationSummary>, DicomError> {
    Receiver::bind(config)?.run(stop, on_event)
}

/// A file name from a SOP Instance UID: the UID itself when it is a plain
/// UID, else a hash (a peer must not choose paths).
fn file_name(uid: &str) -> String {
    if !uid.is_empty() && uid.len() <= 64 && uid.bytes().all(|b| b.is_ascii_digit() || b == b'.') {
        format!("{uid}.dcm")
    } else {
        let h = uid.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3)
        });
        format!("instance-{h:016x}.dcm")
    }
}

#[derive(Debug)]
struct StoreRequest {
    context_id: u8,
    message_id: u16,
    sop_class: String,
    sop_instance: String,
}

enum Command {
    Echo { message_id: u16 },
    Store(StoreRequest),
}

fn parse_command(bytes: &[u8], context_id: u8) -> Result<Command, String> {
    check_dataset(bytes, Encoding::ImplicitLittle)
        .map_err(|e| format!("command is malformed: {e}"))?;
    let ts = entries::IMPLICIT_VR_LITTLE_ENDIAN.erased();
    let obj = InMemDicomObject::read_dataset_with_ts(Cursor::new(bytes), &ts)
        .map_err(|e| format!("command does not parse: {e}"))?;
    let u16_of = |tag: Tag, name: &str| -> Result<u16, String> {
        obj.element(tag)
            .map_err(|_| format!("command without {name}"))?
            .to_int::<u16>()
            .map_err(|e| format!("{name}: {e}"))
    };
    let text = |tag: Tag| {
        obj.element_opt(tag)
            .ok()
            .flatten()
            .and_then(|e| {
                e.to_str()
                    .ok()
                    .map(|s| s.trim_end_matches(['\0', ' ']).to_string())
            })
            .unwrap_or_default()
    };
    let field = u16_of(tags::COMMAND_FIELD, "Command Field")?;
    let message_id = u16_of(tags::MESSAGE_ID, "Message ID")?;
    match field {
        0x0030 => Ok(Command::Echo { message_id }),
        0x0001 => Ok(Command::Store(StoreRequest {
            context_id,
            message_id,
            sop_class: text(tags::AFFECTED_SOP_CLASS_UID),
            sop_instance: text(tags::AFFECTED_SOP_INSTANCE_UID),
        })),
        other => Err(format!("unsupported DIMSE command 0x{other:04X}")),
    }
}

/// Encodes a command set with its group length, in implicit VR little endian.
fn encode_command(elements: Vec<DataElement<InMemDicomObject>>) -> Vec<u8> {
    let ts = entries::IMPLICIT_VR_LITTLE_ENDIAN.erased();
    let body = InMemDicomObject::from_element_iter(elements);
    let mut bytes = Vec::new();
    // Writing to a Vec cannot fail for these small, well-formed values.
    let _ = body.write_dataset_with_ts(&mut bytes, &ts);
    let mut out = Vec::with_capacity(bytes.len() + 12);
    let len = u32::try_from(bytes.len()).unwrap_or(u32::MAX);
    let group_length = InMemDicomObject::from_element_iter([DataElement::new(
        tags::COMMAND_GROUP_LENGTH,
        VR::UL,
        PrimitiveValue::from(len),
    )]);
    let _ = group_length.write_dataset_with_ts(&mut out, &ts);
    out.extend_from_slice(&bytes);
    out
}

fn echo_response(message_id: u16) -> Vec<u8> {
    encode_command(vec![
        DataElement::new(
            tags::AFFECTED_SOP_CLASS_UID,
            VR::UI,
            PrimitiveValue::from(VERIFICATION),
        ),
        DataElement::new(tags::COMMAND_FIELD, VR::US, PrimitiveValue::from(0x8030u16)),
        DataElement::new(
            tags::MESSAGE_ID_BEING_RESPONDED_TO,
            VR::US,
            PrimitiveValue::from(message_id),
        ),
        DataElement::new(
            tags::COMMAND_DATA_SET_TYPE,
            VR::US,
            PrimitiveValue::from(0x0101u16),
        ),
        DataElement::new(tags::STATUS, VR::US, PrimitiveValue::from(STATUS_SUCCESS)),
    ])
}

fn store_response(req: &StoreRequest, status: u16) -> Vec<u8> {
    encode_command(vec![
        DataElement::new(
            tags::AFFECTED_SOP_CLASS_UID,
            VR::UI,
            PrimitiveValue::from(req.sop_class.as_str()),
        ),
        DataElement::new(tags::COMMAND_FIELD, VR::US, PrimitiveValue::from(0x8001u16)),
        DataElement::new(
            tags::MESSAGE_ID_BEING_RESPONDED_TO,
            VR::US,
            PrimitiveValue::from(req.message_id),
        ),
        DataElement::new(
            tags::COMMAND_DATA_SET_TYPE,
            VR::US,
            PrimitiveValue::from(0x0101u16),
        ),
        DataElement::new(tags::STATUS, VR::US, PrimitiveValue::from(status)),
        DataElement::new(
            tags::AFFECTED_SOP_INSTANCE_UID,
            VR::UI,
            PrimitiveValue::from(req.sop_instance.as_str()),
        ),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_names_never_leave_the_folder() {
        assert_eq!(file_name("1.2.3"), "1.2.3.dcm");
        for evil in ["../../etc/passwd", "", "1.2/3", "a".repeat(100).as_str()] {
            let n = file_name(evil);
            assert!(n.starts_with("instance-") && !n.contains('/'), "{n}");
        }
    }

    #[test]
    fn command_round_trip_through_our_encoder() {
        let req = StoreRequest {
            context_id: 3,
            message_id: 7,
            sop_class: CT_IMAGE_STORAGE.into(),
            sop_instance: "1.2.3".into(),
        };
        let bytes = store_response(&req, STATUS_SOP_CLASS_NOT_SUPPORTED);
        let ts = entries::IMPLICIT_VR_LITTLE_ENDIAN.erased();
        let obj = InMemDicomObject::read_dataset_with_ts(Cursor::new(&bytes), &ts).unwrap();
        let gl = obj
            .element(tags::COMMAND_GROUP_LENGTH)
            .unwrap()
            .to_int::<u32>()
            .unwrap();
        assert_eq!(gl as usize, bytes.len() - 12);
        assert_eq!(
            obj.element(tags::STATUS).unwrap().to_int::<u16>().unwrap(),
            0x0122
        );
        assert!(parse_command(&bytes[..bytes.len() - 3], 1).is_err());
    }
}
