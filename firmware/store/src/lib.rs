//! `navi-store`: the configuration that survives power-off, for the joint
//! and the master firmware. `no_std`, no heap.
//!
//! Layers, bottom up:
//! - a blocking `embedded-storage` NOR flash: the STM32F411's on-chip flash
//!   on the boards (embassy-stm32's 16 KiB-sector region), or
//!   [`ram::RamFlash`] in the host tests and the emulator. The store uses
//!   the whole flash it is given (`0..capacity()`), so the board hands it a
//!   window over the store's sectors only;
//! - [`sequential-storage`](https://docs.rs/sequential-storage)'s map: an
//!   append-only log of items over two or more erase pages, with CRCs,
//!   power-fail repair and garbage collection (live items are copied to the
//!   next page before an old page is erased). Its futures run through a
//!   tiny poll loop (`adapter`), since every flash operation here blocks;
//! - a [`record`]: version, length, payload, CRC-32, so a record checks
//!   itself independently of the layer below;
//! - [`Persist`]: each configuration type encodes itself into a payload and
//!   rebuilds itself on top of the running firmware's defaults.
//!   `JointConfig` stores the `(ConfigItem code, u16)` pair of every
//!   `ConfigItem::ALL` item (`JointConfig::get`) and loads them back with
//!   `JointConfig::set` over `JointConfig::for_joint(index)`, so a new
//!   configuration item needs no change here.
//!
//! Loading never fails to give a configuration: [`load`] returns the
//! stored one ([`LoadOutcome::Loaded`]) or the defaults with the reason
//! ([`LoadOutcome::Defaults`]); a [`DefaultsReason::Corrupt`] outcome must
//! latch a `ConfigInvalid` fault. Only a flash driver error is an `Err`
//! (and then the caller boots with the defaults too).
//!
//! Power loss: a save cut at any point leaves either the previous or the
//! new configuration loadable, exactly (tested with a cut at every word
//! program and every erase of a sequence of saves, with garbage collection,
//! in `tests/power_cut.rs`). A damaged newest copy cannot be told apart
//! from a cut save, so [`load`] then returns the previous intact copy if
//! one is still in flash, else the defaults with
//! [`CorruptReason::NoValidCopy`].
//!
//! # When to write, and the flash stall
//!
//! Save only with the joint Locked and the stepper disabled (the core
//! accepts SAVE_CONFIG only then and raises `take_save_request()`). While
//! the STM32F4 programs or erases its flash, every instruction fetch and
//! vector fetch from flash stalls: a 16 KiB sector erase takes 250 ms
//! typical, 500 ms max (128 KiB: 1-2 s; RM0383 / DS10314 at x32
//! parallelism), longer than the 100 ms IWDG period, and no interrupt runs
//! meanwhile (no step tick, no I2C service). Most saves only program
//! ~80 bytes (about 20 words x 16 us); one save in ~200 fills a 16 KiB page
//! and erases the next. Rules for the board:
//! 1. Before a save (and before the boot-time [`load`], which may repair
//!    and so erase after a power cut): lengthen the IWDG to >= 4 s
//!    (prescaler /64, reload 4095: 8.2 s at the nominal 32 kHz LSI, 5.6 s
//!    at its 47 kHz maximum), feed it, save, then restore the normal
//!    period. An erase cannot be interrupted, so feeding "during" it is
//!    impossible.
//! 2. Take the I2C target off the bus for the save (clear ACK and ENGC,
//!    or PE): a joint that ACKs an address and then stalls holds SCL low
//!    and blocks the whole chain. The master sees that joint NAK for up to
//!    ~0.5 s after acknowledging SAVE_CONFIG.
//! 3. Use the 16 KiB sectors 1-3 (`0x0800_4000..0x0801_0000`, 3 pages) for
//!    the store, the image in sector 0 (vector table) and from sector 4 on:
//!    `memory.x` gets `_stext = ORIGIN(FLASH) + 0x10000;` (cortex-m-rt
//!    places `.text` there). probe-rs then never erases the store when
//!    flashing, so the configuration survives a firmware update.

#![no_std]
#![deny(missing_docs)]

mod adapter;
#[cfg(feature = "joint")]
mod joint;
#[cfg(feature = "master")]
mod master;
pub mod ram;
pub mod record;

use core::fmt;

use embedded_storage::nor_flash::NorFlash;
use sequential_storage::cache::{Cache, Uncached};
use sequential_storage::map::{MapConfig, MapStorage};

use adapter::{block_on, Blocking};
pub use record::Persist;
use record::{encode_record, open_record, MAX_RECORD_LEN};

#[cfg(feature = "joint")]
pub use joint::{load_joint, save_joint, MAX_JOINT_ITEMS};
#[cfg(feature = "master")]
pub use master::{load_master, save_master};

/// Offsets of the STM32F411 store sectors 1-3 inside flash bank 1 region 1
/// (the 16 KiB sectors 0-3, based at `0x0800_0000`): what a board's store
/// window must cover.
pub const STM32F411_STORE_SECTORS: core::ops::Range<u32> = 0x4000..0x1_0000;

/// Buffer `sequential-storage` reads items into: the largest record plus
/// the key, rounded up to whole words.
const ITEM_BUF_LEN: usize = (MAX_RECORD_LEN + 1).next_multiple_of(4);

/// Why a stored configuration was not used.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum CorruptReason {
    /// The store holds data but no intact copy of this record: a damaged
    /// copy, or the first save ever was cut by a power loss.
    NoValidCopy,
    /// The store's own bookkeeping is damaged beyond `sequential-storage`'s
    /// repair (an item header, a page marker).
    StoreDamaged,
    /// The record's CRC-32 does not match.
    Crc {
        /// CRC in the record.
        stored: u32,
        /// CRC of the bytes read.
        computed: u32,
    },
    /// Written by firmware with another payload format.
    Version {
        /// Version in the record.
        found: u8,
        /// Version this firmware reads.
        supported: u8,
    },
    /// The record's length fields disagree with its size.
    Length {
        /// Bytes in the record.
        len: usize,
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
            Self::StoreDamaged => write!(
                f,
                "flash store structure damaged; save again (the store is rewritten)"
            ),
            Self::Crc { stored, computed } => write!(
                f,
                "record CRC {stored:#010x} != computed {computed:#010x}; save again"
            ),
            Self::Version { found, supported } => write!(
                f,
                "record format version {found}, this firmware reads {supported}; configure and save again"
            ),
            Self::Length { len } => write!(f, "record length {len} inconsistent; save again"),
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
    Written,
    /// The stored copy was already identical: nothing written (no wear).
    Unchanged,
    /// The store was damaged beyond repair, so it was erased and the new
    /// copy written into the empty store (older copies are gone).
    WrittenAfterErase,
}

/// Errors of [`load`] and [`save`]; `E` is the flash driver's error.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum StoreError<E> {
    /// The flash driver failed (on the board: a flash programming error
    /// flag, or write protection in the option bytes).
    Flash(E),
    /// The flash's page size or capacity cannot hold a store (at least 2
    /// erase pages, page size a multiple of the word size).
    Geometry,
    /// The configuration is refused before writing (it would not load).
    Refused(CorruptReason),
    /// The record does not fit [`record::MAX_RECORD_LEN`] (a firmware bug).
    TooLarge,
    /// The store is full of other records (more kinds than pages hold).
    Full,
    /// The copy read back after writing differs: the flash is failing.
    Verify,
    /// The flash driver did not complete within the poll bound (only a
    /// non-blocking driver could do this; the boards use blocking ones).
    WouldBlock,
    /// `sequential-storage` reported an internal error (a bug there).
    Internal,
}

impl<E: fmt::Debug> fmt::Display for StoreError<E> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Flash(e) => write!(f, "flash driver error {e:?}; check write protection"),
            Self::Geometry => write!(f, "flash window too small for a store (needs >= 2 pages)"),
            Self::Refused(r) => write!(f, "configuration not saved: {r}"),
            Self::TooLarge => write!(f, "record larger than {MAX_RECORD_LEN} bytes"),
            Self::Full => write!(f, "store full; erase it and save again"),
            Self::Verify => write!(f, "read-back differs after write; the flash is failing"),
            Self::WouldBlock => write!(f, "flash driver did not complete"),
            Self::Internal => write!(f, "internal store error"),
        }
    }
}

type Map<'f, F> = MapStorage<u8, Blocking<&'f mut F>, Cache<Uncached, Uncached, Uncached, u8>>;

fn open<F: NorFlash>(flash: &mut F) -> Result<Map<'_, F>, StoreError<F::Error>> {
    let capacity = u32::try_from(flash.capacity()).map_err(|_| StoreError::Geometry)?;
    // Round down to whole pages so a window that is not a page multiple
    // still works on its complete pages.
    let end = capacity - capacity % (F::ERASE_SIZE.max(1) as u32);
    let config =
        MapConfig::<Blocking<&mut F>>::try_new(0..end).map_err(|_| StoreError::Geometry)?;
    Ok(MapStorage::new(
        Blocking(flash),
        config,
        Cache::new_uncached(),
    ))
}

/// A `sequential-storage` error other than "corrupted" as a [`StoreError`].
fn store_error<E>(e: sequential_storage::Error<E>) -> StoreError<E> {
    match e {
        sequential_storage::Error::Storage { value, .. } => StoreError::Flash(value),
        sequential_storage::Error::FullStorage => StoreError::Full,
        sequential_storage::Error::ItemTooBig
        | sequential_storage::Error::BufferTooSmall(_)
        | sequential_storage::Error::BufferTooBig => StoreError::TooLarge,
        _ => StoreError::Internal,
    }
}

/// Whether the whole flash reads as erased.
fn is_blank<F: NorFlash>(flash: &mut F) -> Result<bool, F::Error> {
    let mut chunk = [0u8; 64];
    let capacity = flash.capacity();
    let mut offset = 0;
    while offset < capacity {
        let n = chunk.len().min(capacity - offset);
        flash.read(offset as u32, &mut chunk[..n])?;
        if chunk[..n].iter().any(|&b| b != 0xFF) {
            return Ok(false);
        }
        offset += n;
    }
    Ok(true)
}

/// Loads the stored `T`, or returns `defaults` with the reason.
///
/// May write to flash: after a power cut `sequential-storage` repairs a
/// half-written page (re-erasing it), so apply the watchdog rule of the
/// crate docs before calling it at boot.
pub fn load<F: NorFlash, T: Persist>(
    flash: &mut F,
    defaults: T,
) -> Result<(T, LoadOutcome), StoreError<F::Error>> {
    let corrupt = |reason| LoadOutcome::Defaults(DefaultsReason::Corrupt { reason });
    let mut buf = [0u8; ITEM_BUF_LEN];
    let fetched = {
        let mut map = open(flash)?;
        block_on(map.fetch_item::<&[u8]>(&mut buf, &T::KEY)).ok_or(StoreError::WouldBlock)?
    };
    match fetched {
        Ok(Some(record)) => match open_record::<T>(record).and_then(|p| T::decode(&defaults, p)) {
            Ok(value) => Ok((value, LoadOutcome::Loaded)),
            Err(reason) => Ok((defaults, corrupt(reason))),
        },
        Ok(None) => {
            if is_blank(flash).map_err(StoreError::Flash)? {
                Ok((defaults, LoadOutcome::Defaults(DefaultsReason::NoRecord)))
            } else {
                Ok((defaults, corrupt(CorruptReason::NoValidCopy)))
            }
        }
        Err(sequential_storage::Error::Storage { value, .. }) => Err(StoreError::Flash(value)),
        // Unrepairable structure, an item too large for this firmware's
        // buffer or a key that does not parse: the store is not usable.
        Err(_) => Ok((defaults, corrupt(CorruptReason::StoreDamaged))),
    }
}

/// Stores `value` (after [`Persist::validate`]), then reads it back.
///
/// Call only with the joint Locked and the stepper disabled, and with the
/// watchdog lengthened (crate docs): it may erase a sector.
pub fn save<F: NorFlash, T: Persist>(
    flash: &mut F,
    value: &T,
) -> Result<SaveOutcome, StoreError<F::Error>> {
    value.validate().map_err(StoreError::Refused)?;
    let mut record = [0u8; MAX_RECORD_LEN];
    let n = encode_record(value, &mut record).ok_or(StoreError::TooLarge)?;
    let record = &record[..n];
    let mut buf = [0u8; ITEM_BUF_LEN];
    let mut map = open(flash)?;

    // An identical copy costs nothing to keep: no write, no wear.
    if let Ok(Some(current)) =
        block_on(map.fetch_item::<&[u8]>(&mut buf, &T::KEY)).ok_or(StoreError::WouldBlock)?
    {
        if current == record {
            return Ok(SaveOutcome::Unchanged);
        }
    }

    let stored =
        block_on(map.store_item(&mut buf, &T::KEY, &record)).ok_or(StoreError::WouldBlock)?;
    let outcome = match stored {
        Ok(()) => SaveOutcome::Written,
        Err(sequential_storage::Error::Corrupted { .. }) => {
            // Damaged beyond the crate's own repair: the stored copies are
            // unreadable anyway, and `value` is in RAM. Start afresh.
            block_on(map.erase_all())
                .ok_or(StoreError::WouldBlock)?
                .map_err(store_error)?;
            block_on(map.store_item(&mut buf, &T::KEY, &record))
                .ok_or(StoreError::WouldBlock)?
                .map_err(store_error)?;
            SaveOutcome::WrittenAfterErase
        }
        Err(e) => return Err(store_error(e)),
    };

    match block_on(map.fetch_item::<&[u8]>(&mut buf, &T::KEY)).ok_or(StoreError::WouldBlock)? {
        Ok(Some(back)) if back == record => Ok(outcome),
        Ok(_) => Err(StoreError::Verify),
        Err(e) => Err(store_error(e)),
    }
}

/// Erases the whole store (every record): the next [`load`] returns the
/// defaults with [`DefaultsReason::NoRecord`]. Same stall rules as
/// [`save`].
pub fn erase_all<F: NorFlash>(flash: &mut F) -> Result<(), StoreError<F::Error>> {
    let mut map = open(flash)?;
    block_on(map.erase_all())
        .ok_or(StoreError::WouldBlock)?
        .map_err(store_error)
}
