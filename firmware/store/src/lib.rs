//! `navi-store`: the configuration that survives power-off, for the joint
//! and the master firmware. `no_std`, no heap, no executor.
//!
//! Layers, bottom up:
//! - a blocking `embedded-storage` NOR flash: the STM32F411's on-chip flash
//!   on the boards (a window over the store's 16 KiB sectors), or
//!   [`ram::RamFlash`] in the host tests and the emulator. The store uses
//!   the whole flash it is given (`0..capacity()`, at least 2 erase pages);
//! - a ring of pages cut into fixed [`record::SLOT_LEN`]-byte slots. A save
//!   appends one [`record`] (kind, sequence number, version, payload,
//!   CRC-32) to the first blank slot after the newest copy; when that page
//!   is full it erases the *next* page and starts there. The page holding
//!   the newest copy is never erased, so a power cut at any point leaves
//!   it intact. A load scans every slot and takes the CRC-valid record with
//!   the highest sequence number; it never writes;
//! - [`Persist`]: each configuration type encodes itself into a payload and
//!   rebuilds itself on top of the running firmware's defaults.
//!   `JointConfig` stores the `(ConfigItem code, u16)` pair of every
//!   `ConfigItem::ALL` item (`JointConfig::get`) and loads them back with
//!   `JointConfig::set` over `JointConfig::for_joint(index)`, so a new
//!   configuration item needs no change here.
//!
//! One flash window holds one record kind (each MCU stores exactly one:
//! the joint its `JointConfig`, the master its `MasterConfig`); a record
//! of another kind (other firmware ran on this MCU) is not loaded, and the
//! next save supersedes it.
//!
//! Loading always gives a configuration: [`load`] returns the stored one
//! ([`LoadOutcome::Loaded`]) or the defaults with the reason
//! ([`LoadOutcome::Defaults`]); a [`DefaultsReason::Corrupt`] outcome must
//! latch a `ConfigInvalid` fault. Only a flash driver error is an `Err`
//! (and then the caller boots with the defaults and the fault too).
//!
//! Power loss: a save cut at any word program or erase (cleanly, with a
//! half-programmed word, or with a page erased only in its first or only in
//! its second half) leaves exactly the previous or the new configuration
//! loadable: `tests/power_cut.rs`. A damaged newest copy cannot be told
//! apart from a cut save, so [`load`] then returns the previous intact copy
//! if one is still in flash, else the defaults with
//! [`CorruptReason::NoValidCopy`].
//!
//! Why not `sequential-storage` (the issue suggests it): version 8.0.2 was
//! tried first. It survives clean cuts and torn writes, but a page erase
//! cut so that the page's end marker is erased and its start marker is not
//! (the erase order inside a flash sector is not specified; embedded-storage
//! says "contents of the page are undefined") makes that page look
//! "partially open" with its old items, and the next fetch returns a value
//! saved many saves earlier: a wrong configuration loaded, the one thing
//! the store must never do (`tests/sequential_storage.rs` reproduces it).
//! Its "newest" is positional; here it is a sequence number under a CRC,
//! so half-erased leftovers can only ever be older.
//!
//! # When to write, and the flash stall
//!
//! Save only with the joint Locked and the stepper disabled (the core
//! accepts SAVE_CONFIG only then and raises `take_save_request()`). While
//! the STM32F4 programs or erases its flash, every instruction fetch and
//! vector fetch from flash stalls: a 16 KiB sector erase takes 250 ms
//! typical, 500 ms max (128 KiB: 1-2 s; DS10314 at x32 parallelism),
//! longer than the 100 ms IWDG period, and no interrupt runs meanwhile (no
//! step tick, no I2C service). A save programs one slot (at most 32 words,
//! 16 us each: about 0.5 ms); one save in 128 (16 KiB / 128 B) erases the
//! next sector first. Rules for the board:
//! 1. Before a save, lengthen the IWDG to >= 4 s (prescaler /64, reload
//!    4095: 8.2 s at the nominal 32 kHz LSI, 5.6 s at its 47 kHz maximum),
//!    feed it, save, then restore the normal period. An erase cannot be
//!    interrupted, so feeding "during" it is impossible. [`load`] never
//!    writes, so boot needs nothing special.
//! 2. Take the I2C target off the bus for the save (clear ACK and ENGC,
//!    or PE): a joint that ACKs an address and then stalls holds SCL low
//!    and blocks the whole chain. The master sees that joint NAK for up to
//!    ~0.5 s after acknowledging SAVE_CONFIG.
//! 3. Use the 16 KiB sectors 1-3 ([`STM32F411_STORE_SECTORS`],
//!    `0x0800_4000..0x0801_0000`, 3 pages of 128 slots) for the store, the
//!    image in sector 0 (vector table) and from sector 4 on: `memory.x`
//!    gets `_stext = ORIGIN(FLASH) + 0x10000;` (cortex-m-rt places `.text`
//!    there). probe-rs then never erases the store when flashing, so the
//!    configuration survives a firmware update.

#![no_std]
#![deny(missing_docs)]

#[cfg(feature = "joint")]
mod joint;
#[cfg(feature = "master")]
mod master;
pub mod ram;
pub mod record;

use core::fmt;

use embedded_storage::nor_flash::NorFlash;

pub use record::Persist;
use record::{check_slot, encode_record, is_blank, payload_of, Header, SLOT_LEN};

#[cfg(feature = "joint")]
pub use joint::{load_joint, save_joint, MAX_JOINT_ITEMS};
#[cfg(feature = "master")]
pub use master::{load_master, save_master};

/// Offsets of the STM32F411 store sectors 1-3 inside flash bank 1 region 1
/// (the 16 KiB sectors 0-3, based at `0x0800_0000`): what a board's store
/// window must cover.
pub const STM32F411_STORE_SECTORS: core::ops::Range<u32> = 0x4000..0x1_0000;

/// Why a stored configuration was not used.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum CorruptReason {
    /// The store holds data but no intact copy of this record: a damaged
    /// copy, or the first save ever was cut by a power loss.
    NoValidCopy,
    /// The newest record in the window is of another kind (the window was
    /// used by other firmware, e.g. a master image on a joint board); the
    /// next save replaces it.
    OtherKind {
        /// Kind of the record found.
        key: u8,
    },
    /// Written by firmware with another payload format.
    Version {
        /// Version in the record.
        found: u8,
        /// Version this firmware reads.
        supported: u8,
    },
    /// The payload's layout is wrong (count and length disagree).
    Malformed,
    /// A configuration item this firmware does not know (written by newer
    /// firmware): save the configuration again with this one.
    UnknownItem(u8),
    /// The same item twice in one record.
    DuplicateItem(u8),
    /// The record belongs to another joint position (the board was moved
    /// or rebuilt with another `NAVI_JOINT_INDEX`): configure and save it
    /// for its new place.
    WrongJoint {
        /// Joint index in the record.
        stored: u8,
        /// Joint index of this firmware.
        expected: u8,
    },
    /// This firmware refuses a stored item value (`JointConfig::set`).
    #[cfg(feature = "joint")]
    JointRefused {
        /// The item.
        item: navi_protocol::i2c::ConfigItem,
        /// Its stored value.
        value: u16,
        /// Why it was refused.
        error: navi_joint::config::ConfigError,
    },
    /// The joint configuration as a whole is invalid.
    #[cfg(feature = "joint")]
    JointInvalid(navi_joint::config::ConfigError),
    /// The master configuration is invalid (`MasterConfig::validate`).
    #[cfg(feature = "master")]
    MasterInvalid(navi_master::ConfigError),
}

impl fmt::Display for CorruptReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::NoValidCopy => write!(
                f,
                "no intact stored copy (damaged, or the first save was cut); configure and save again"
            ),
            Self::OtherKind { key } => write!(
                f,
                "store holds a record of kind {key:#04x} from other firmware; configure and save"
            ),
            Self::Version { found, supported } => write!(
                f,
                "record format version {found}, this firmware reads {supported}; configure and save again"
            ),
            Self::Malformed => write!(f, "record payload malformed; save again"),
            Self::UnknownItem(c) => write!(
                f,
                "stored config item {c:#04x} unknown to this firmware; configure and save again"
            ),
            Self::DuplicateItem(c) => write!(f, "stored config item {c:#04x} twice; save again"),
            Self::WrongJoint { stored, expected } => write!(
                f,
                "stored configuration is for joint {stored}, this is joint {expected}; configure and save it"
            ),
            #[cfg(feature = "joint")]
            Self::JointRefused { item, value, error } => write!(
                f,
                "stored {item:?} = {value} refused by this firmware ({error}); configure and save again"
            ),
            #[cfg(feature = "joint")]
            Self::JointInvalid(e) => write!(f, "stored joint configuration invalid: {e}"),
            #[cfg(feature = "master")]
            Self::MasterInvalid(e) => write!(f, "stored master configuration invalid: {e}"),
        }
    }
}

/// Why [`load`] returned the defaults.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum DefaultsReason {
    /// Nothing was ever stored (the store is blank): normal on a new board.
    NoRecord,
    /// A stored copy exists but cannot be used: latch `ConfigInvalid`.
    Corrupt {
        /// What is wrong with it.
        reason: CorruptReason,
    },
}

/// Where the configuration [`load`] returned comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum LoadOutcome {
    /// The stored configuration.
    Loaded,
    /// The firmware's defaults.
    Defaults(DefaultsReason),
}

impl LoadOutcome {
    /// Whether the device must report a configuration fault
    /// (`FaultCode::ConfigInvalid`): a stored copy existed but was refused.
    pub fn is_fault(&self) -> bool {
        matches!(self, Self::Defaults(DefaultsReason::Corrupt { .. }))
    }
}

/// What [`save`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum SaveOutcome {
    /// A new copy was written and read back.
    Written {
        /// Whether a page was erased first (the long stall).
        erased: bool,
    },
    /// The newest copy was already identical: nothing written (no wear).
    Unchanged,
}

/// Errors of [`load`] and [`save`]; `E` is the flash driver's error.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum StoreError<E> {
    /// The flash driver failed (on the board: a flash programming error
    /// flag, or write protection in the option bytes).
    Flash(E),
    /// The flash window cannot hold a store: it needs at least 2 erase
    /// pages, each a multiple of [`record::SLOT_LEN`], and a word size
    /// dividing it.
    Geometry,
    /// The configuration is refused before writing (it would not load).
    Refused(CorruptReason),
    /// The payload does not fit a slot (a firmware bug; the joint's item
    /// count is checked at compile time).
    TooLarge,
    /// The erased page or the written slot reads back wrong: the flash is
    /// failing (or its write protection is on).
    Verify,
    /// 2^32 saves: the sequence number would wrap (never in practice).
    SequenceExhausted,
}

impl<E: fmt::Debug> fmt::Display for StoreError<E> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Flash(e) => write!(f, "flash driver error {e:?}; check write protection"),
            Self::Geometry => write!(
                f,
                "flash window unusable: needs >= 2 pages, each a multiple of {SLOT_LEN} bytes"
            ),
            Self::Refused(r) => write!(f, "configuration not saved: {r}"),
            Self::TooLarge => write!(f, "record larger than a {SLOT_LEN}-byte slot"),
            Self::Verify => write!(
                f,
                "flash reads back wrong after erase/write; the flash is failing"
            ),
            Self::SequenceExhausted => write!(f, "sequence number exhausted; erase the store"),
        }
    }
}

/// Pages and slots of a flash window.
#[derive(Clone, Copy)]
struct Geometry {
    page_len: u32,
    pages: u32,
    slots_per_page: u32,
}

impl Geometry {
    fn of<F: NorFlash>(flash: &F) -> Result<Self, StoreError<F::Error>> {
        let page_len = F::ERASE_SIZE;
        let word = F::WRITE_SIZE.max(F::READ_SIZE).max(1);
        if page_len == 0 || !page_len.is_multiple_of(SLOT_LEN) || !SLOT_LEN.is_multiple_of(word) {
            return Err(StoreError::Geometry);
        }
        let pages = flash.capacity() / page_len;
        // Offsets are u32: the used part of the window must fit.
        if pages < 2 || u32::try_from(pages * page_len).is_err() {
            return Err(StoreError::Geometry);
        }
        Ok(Self {
            page_len: u32::try_from(page_len).map_err(|_| StoreError::Geometry)?,
            pages: u32::try_from(pages).map_err(|_| StoreError::Geometry)?,
            slots_per_page: (page_len / SLOT_LEN) as u32,
        })
    }

    fn offset(&self, page: u32, slot: u32) -> u32 {
        page * self.page_len + slot * SLOT_LEN as u32
    }
}

/// Where the newest record is.
#[derive(Clone, Copy)]
struct Newest {
    page: u32,
    slot: u32,
    header: Header,
}

/// What a scan of the whole window found.
struct Scan {
    /// The CRC-valid record with the highest sequence number; its bytes
    /// are in the scan buffer.
    newest: Option<Newest>,
    /// Whether any slot was programmed at all.
    any_data: bool,
}

/// Reads every slot; leaves the newest record's slot in `buf`.
fn scan<F: NorFlash>(
    flash: &mut F,
    g: &Geometry,
    buf: &mut [u8; SLOT_LEN],
) -> Result<Scan, StoreError<F::Error>> {
    let mut found = Scan {
        newest: None,
        any_data: false,
    };
    for page in 0..g.pages {
        for slot in 0..g.slots_per_page {
            flash
                .read(g.offset(page, slot), buf)
                .map_err(StoreError::Flash)?;
            found.any_data |= !is_blank(buf);
            if let Some(header) = check_slot(buf) {
                if found.newest.is_none_or(|n| header.seq > n.header.seq) {
                    found.newest = Some(Newest { page, slot, header });
                }
            }
        }
    }
    if let Some(n) = found.newest {
        flash
            .read(g.offset(n.page, n.slot), buf)
            .map_err(StoreError::Flash)?;
    }
    Ok(found)
}

/// Loads the stored `T`, or returns `defaults` with the reason. Reads only.
pub fn load<F: NorFlash, T: Persist>(
    flash: &mut F,
    defaults: T,
) -> Result<(T, LoadOutcome), StoreError<F::Error>> {
    let corrupt = |reason| LoadOutcome::Defaults(DefaultsReason::Corrupt { reason });
    let g = Geometry::of(flash)?;
    let mut buf = [0u8; SLOT_LEN];
    let found = scan(flash, &g, &mut buf)?;
    Ok(match found.newest {
        Some(n) if n.header.key != T::KEY => (
            defaults,
            corrupt(CorruptReason::OtherKind { key: n.header.key }),
        ),
        Some(n) => match payload_of::<T>(&buf, &n.header).and_then(|p| T::decode(&defaults, p)) {
            Ok(value) => (value, LoadOutcome::Loaded),
            Err(reason) => (defaults, corrupt(reason)),
        },
        None if !found.any_data => (defaults, LoadOutcome::Defaults(DefaultsReason::NoRecord)),
        None => (defaults, corrupt(CorruptReason::NoValidCopy)),
    })
}

/// Whether every slot of `page` reads erased.
fn page_is_blank<F: NorFlash>(
    flash: &mut F,
    g: &Geometry,
    page: u32,
    buf: &mut [u8; SLOT_LEN],
) -> Result<bool, StoreError<F::Error>> {
    for slot in 0..g.slots_per_page {
        flash
            .read(g.offset(page, slot), buf)
            .map_err(StoreError::Flash)?;
        if !is_blank(buf) {
            return Ok(false);
        }
    }
    Ok(true)
}

/// Erases `page` and checks it reads blank.
fn erase_page<F: NorFlash>(
    flash: &mut F,
    g: &Geometry,
    page: u32,
    buf: &mut [u8; SLOT_LEN],
) -> Result<(), StoreError<F::Error>> {
    let start = g.offset(page, 0);
    flash
        .erase(start, start + g.page_len)
        .map_err(StoreError::Flash)?;
    if page_is_blank(flash, g, page, buf)? {
        Ok(())
    } else {
        Err(StoreError::Verify)
    }
}

/// Stores `value` (after [`Persist::validate`]) as the newest copy, then
/// reads it back.
///
/// Call only with the joint Locked and the stepper disabled, and with the
/// watchdog lengthened (crate docs): it may erase a page.
pub fn save<F: NorFlash, T: Persist>(
    flash: &mut F,
    value: &T,
) -> Result<SaveOutcome, StoreError<F::Error>> {
    value.validate().map_err(StoreError::Refused)?;
    let g = Geometry::of(flash)?;
    let mut buf = [0u8; SLOT_LEN];
    let found = scan(flash, &g, &mut buf)?;

    let mut record = [0xFFu8; SLOT_LEN];
    let (seq, target) = match found.newest {
        Some(n) => {
            // Same bytes under the same sequence number: nothing to do. (A
            // newest record of another kind, left by other firmware on this
            // MCU, never compares equal: the running firmware's record
            // goes after it and becomes the newest.)
            encode_record(value, n.header.seq, &mut record).ok_or(StoreError::TooLarge)?;
            if record == buf {
                return Ok(SaveOutcome::Unchanged);
            }
            let seq = n
                .header
                .seq
                .checked_add(1)
                .ok_or(StoreError::SequenceExhausted)?;
            // The first blank slot after the newest copy in its page (a
            // slot cut by power loss is skipped), else the next page.
            let mut target = None;
            for slot in n.slot + 1..g.slots_per_page {
                flash
                    .read(g.offset(n.page, slot), &mut buf)
                    .map_err(StoreError::Flash)?;
                if is_blank(&buf) {
                    target = Some((n.page, slot, false));
                    break;
                }
            }
            match target {
                Some(t) => (seq, t),
                None => {
                    let next = (n.page + 1) % g.pages;
                    (seq, (next, 0, !page_is_blank(flash, &g, next, &mut buf)?))
                }
            }
        }
        // No valid copy: start at page 0, erased first unless blank.
        None => (1, (0, 0, !page_is_blank(flash, &g, 0, &mut buf)?)),
    };
    let (page, slot, erase) = target;
    let len = encode_record(value, seq, &mut record).ok_or(StoreError::TooLarge)?;

    // Never the page holding the newest copy: that copy survives any cut.
    if erase {
        erase_page(flash, &g, page, &mut buf)?;
    }
    let words = len.next_multiple_of(F::WRITE_SIZE.max(1));
    let at = g.offset(page, slot);
    flash
        .write(at, &record[..words])
        .map_err(StoreError::Flash)?;
    flash.read(at, &mut buf).map_err(StoreError::Flash)?;
    if buf != record {
        return Err(StoreError::Verify);
    }
    Ok(SaveOutcome::Written { erased: erase })
}

/// Erases the whole window (every record): the next [`load`] returns the
/// defaults with [`DefaultsReason::NoRecord`]. Same stall rules as
/// [`save`], once per page.
pub fn erase_all<F: NorFlash>(flash: &mut F) -> Result<(), StoreError<F::Error>> {
    let g = Geometry::of(flash)?;
    let mut buf = [0u8; SLOT_LEN];
    for page in 0..g.pages {
        erase_page(flash, &g, page, &mut buf)?;
    }
    Ok(())
}
