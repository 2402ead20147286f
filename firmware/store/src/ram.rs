//! A NOR flash in RAM for the host tests and the emulator, with power-cut
//! injection.
//!
//! It behaves like the STM32F4's on-chip flash as the store sees it: erase
//! works on whole pages (`PAGE` bytes) and sets them to `0xFF`, a write
//! programs whole 32-bit words (offset and length multiples of 4) and can
//! only clear bits (the stored value becomes `old & new`), reads are byte
//! granular.
//!
//! Power cuts: [`RamFlash::cut_after`] arms a cut at the N-th *operation*
//! from now, where one operation is one word program or one page erase.
//! With [`Cut::Clean`] the N-th operation does not happen at all; with
//! [`Cut::Torn`] it happens partly (a word with only some of its bits
//! programmed, a page erased only in its first half). The cut operation and
//! every later one fail with [`RamFlashError::PowerCut`] (reads too: the
//! CPU is off) until [`RamFlash::power_on`] "reboots" the flash, keeping
//! its contents.

use embedded_storage::nor_flash::{
    ErrorType, MultiwriteNorFlash, NorFlash, NorFlashError, NorFlashErrorKind, ReadNorFlash,
};

/// Word size of the STM32F4 flash programmed with PSIZE = x32.
pub const WORD_SIZE: usize = 4;

/// How the operation at the cut point ends.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cut {
    /// The operation does not start: nothing changes.
    Clean,
    /// The operation is interrupted halfway: a word program clears only
    /// every other bit it should clear (a partly programmed word); a page
    /// erase sets only the first half of the page to `0xFF`.
    Torn,
    /// Like `Torn` for a word; a page erase sets only the *second* half of
    /// the page to `0xFF` (the erase order inside a sector is not
    /// documented, so both halves are tried).
    TornTail,
    /// "Undefined" (embedded-storage's word for an interrupted erase),
    /// from a seed: a word program clears a pseudo-random subset of the
    /// bits it should clear; a page erase leaves each byte of the page
    /// either as it was, erased, or pseudo-random garbage.
    Random(u32),
}

/// xorshift32: a tiny deterministic generator for [`Cut::Random`].
fn next_random(state: &mut u32) -> u32 {
    let mut x = if *state == 0 { 0x9E37_79B9 } else { *state };
    x ^= x << 13;
    x ^= x >> 17;
    x ^= x << 5;
    *state = x;
    x
}

/// Errors of the RAM flash.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RamFlashError {
    /// Offset or length not a multiple of the word (write) or page (erase).
    NotAligned,
    /// Range outside the flash.
    OutOfBounds,
    /// The power was cut (see [`RamFlash::cut_after`]); call
    /// [`RamFlash::power_on`] to continue.
    PowerCut,
}

impl NorFlashError for RamFlashError {
    fn kind(&self) -> NorFlashErrorKind {
        match self {
            RamFlashError::NotAligned => NorFlashErrorKind::NotAligned,
            RamFlashError::OutOfBounds => NorFlashErrorKind::OutOfBounds,
            RamFlashError::PowerCut => NorFlashErrorKind::Other,
        }
    }
}

/// Operation counters (since creation), for tests and wear figures.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Stats {
    /// Words programmed.
    pub words_written: u32,
    /// Words programmed that were not fully erased before (allowed on the
    /// F4, which has no ECC, but `sequential-storage` should not need it).
    pub words_rewritten: u32,
    /// Pages erased.
    pub pages_erased: u32,
}

/// `SIZE` bytes of NOR flash in pages of `PAGE` bytes (`SIZE` a multiple
/// of `PAGE`, `PAGE` a multiple of 4: checked at compile time).
#[derive(Clone, Debug)]
pub struct RamFlash<const SIZE: usize, const PAGE: usize> {
    mem: [u8; SIZE],
    /// Operations performed since the last `cut_after` (or creation).
    ops: u32,
    cut: Option<(u32, Cut)>,
    powered: bool,
    stats: Stats,
}

impl<const SIZE: usize, const PAGE: usize> Default for RamFlash<SIZE, PAGE> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const SIZE: usize, const PAGE: usize> RamFlash<SIZE, PAGE> {
    const GEOMETRY_OK: () = assert!(
        PAGE > 0 && PAGE.is_multiple_of(WORD_SIZE) && SIZE.is_multiple_of(PAGE),
        "RamFlash: SIZE must be a multiple of PAGE, PAGE a multiple of 4"
    );

    /// An erased flash (all `0xFF`), powered, no cut armed.
    pub const fn new() -> Self {
        // Evaluated per instantiation: a bad geometry does not compile.
        #[allow(clippy::let_unit_value)]
        let () = Self::GEOMETRY_OK;
        Self {
            mem: [0xFF; SIZE],
            ops: 0,
            cut: None,
            powered: true,
            stats: Stats {
                words_written: 0,
                words_rewritten: 0,
                pages_erased: 0,
            },
        }
    }

    /// The raw contents.
    pub fn bytes(&self) -> &[u8] {
        &self.mem
    }

    /// The raw contents, writable without NOR rules (to inject bit rot).
    pub fn bytes_mut(&mut self) -> &mut [u8] {
        &mut self.mem
    }

    /// Operations (word programs + page erases) since the last
    /// [`Self::cut_after`] or [`Self::reset_ops`].
    pub fn ops(&self) -> u32 {
        self.ops
    }

    /// Restarts the operation count at 0 (no cut armed).
    pub fn reset_ops(&mut self) {
        self.ops = 0;
        self.cut = None;
    }

    /// Counters since creation.
    pub fn stats(&self) -> Stats {
        self.stats
    }

    /// Arms a power cut at operation `n` from now (0 = the very next word
    /// program or erase), ending as `how` says.
    pub fn cut_after(&mut self, n: u32, how: Cut) {
        self.ops = 0;
        self.cut = Some((n, how));
    }

    /// Whether the power is on (false after a cut until [`Self::power_on`]).
    pub fn is_powered(&self) -> bool {
        self.powered
    }

    /// Restores power after a cut (a reboot): contents stay, the cut is
    /// disarmed, the operation count restarts.
    pub fn power_on(&mut self) {
        self.powered = true;
        self.reset_ops();
    }

    /// Counts one operation; returns how it must end: `Ok(None)` = in
    /// full, `Ok(Some(cut))` = interrupted this way (power is then off).
    fn begin_op(&mut self) -> Result<Option<Cut>, RamFlashError> {
        if !self.powered {
            return Err(RamFlashError::PowerCut);
        }
        let index = self.ops;
        self.ops = self.ops.saturating_add(1);
        match self.cut {
            Some((n, how)) if n == index => {
                self.powered = false;
                Ok(Some(how))
            }
            _ => Ok(None),
        }
    }

    fn program_word(&mut self, at: usize, word: [u8; WORD_SIZE]) -> Result<(), RamFlashError> {
        let cut = self.begin_op()?;
        let cell = &mut self.mem[at..at + WORD_SIZE];
        if cell.iter().any(|&b| b != 0xFF) {
            self.stats.words_rewritten += 1;
        }
        match cut {
            None => {
                for (c, w) in cell.iter_mut().zip(word) {
                    *c &= w;
                }
                self.stats.words_written += 1;
                Ok(())
            }
            Some(Cut::Clean) => Err(RamFlashError::PowerCut),
            Some(Cut::Torn | Cut::TornTail) => {
                // Of the bits this write would clear, clear every other
                // one: a word that is neither old nor new.
                for (c, w) in cell.iter_mut().zip(word) {
                    let to_clear = *c & !w;
                    *c &= !(to_clear & 0b0101_0101);
                }
                Err(RamFlashError::PowerCut)
            }
            Some(Cut::Random(mut seed)) => {
                let mask = next_random(&mut seed).to_le_bytes();
                for ((c, w), m) in cell.iter_mut().zip(word).zip(mask) {
                    let to_clear = *c & !w;
                    *c &= !(to_clear & m);
                }
                Err(RamFlashError::PowerCut)
            }
        }
    }

    fn erase_page(&mut self, start: usize) -> Result<(), RamFlashError> {
        let cut = self.begin_op()?;
        let page = &mut self.mem[start..start + PAGE];
        match cut {
            None => {
                page.fill(0xFF);
                self.stats.pages_erased += 1;
                Ok(())
            }
            Some(Cut::Clean) => Err(RamFlashError::PowerCut),
            Some(Cut::Torn) => {
                page[..PAGE / 2].fill(0xFF);
                Err(RamFlashError::PowerCut)
            }
            Some(Cut::TornTail) => {
                page[PAGE / 2..].fill(0xFF);
                Err(RamFlashError::PowerCut)
            }
            Some(Cut::Random(mut seed)) => {
                for b in page.iter_mut() {
                    let r = next_random(&mut seed);
                    match r % 3 {
                        0 => {}
                        1 => *b = 0xFF,
                        _ => *b = (r >> 8) as u8,
                    }
                }
                Err(RamFlashError::PowerCut)
            }
        }
    }
}

impl<const SIZE: usize, const PAGE: usize> ErrorType for RamFlash<SIZE, PAGE> {
    type Error = RamFlashError;
}

impl<const SIZE: usize, const PAGE: usize> ReadNorFlash for RamFlash<SIZE, PAGE> {
    const READ_SIZE: usize = 1;

    fn read(&mut self, offset: u32, bytes: &mut [u8]) -> Result<(), Self::Error> {
        if !self.powered {
            return Err(RamFlashError::PowerCut);
        }
        let start = offset as usize;
        let end = start
            .checked_add(bytes.len())
            .filter(|&e| e <= SIZE)
            .ok_or(RamFlashError::OutOfBounds)?;
        bytes.copy_from_slice(&self.mem[start..end]);
        Ok(())
    }

    fn capacity(&self) -> usize {
        SIZE
    }
}

impl<const SIZE: usize, const PAGE: usize> NorFlash for RamFlash<SIZE, PAGE> {
    const WRITE_SIZE: usize = WORD_SIZE;
    const ERASE_SIZE: usize = PAGE;

    fn erase(&mut self, from: u32, to: u32) -> Result<(), Self::Error> {
        let (from, to) = (from as usize, to as usize);
        if from > to || to > SIZE {
            return Err(RamFlashError::OutOfBounds);
        }
        if from % PAGE != 0 || to % PAGE != 0 {
            return Err(RamFlashError::NotAligned);
        }
        for start in (from..to).step_by(PAGE) {
            self.erase_page(start)?;
        }
        Ok(())
    }

    fn write(&mut self, offset: u32, bytes: &[u8]) -> Result<(), Self::Error> {
        let start = offset as usize;
        if !start.is_multiple_of(WORD_SIZE) || !bytes.len().is_multiple_of(WORD_SIZE) {
            return Err(RamFlashError::NotAligned);
        }
        if start.checked_add(bytes.len()).is_none_or(|e| e > SIZE) {
            return Err(RamFlashError::OutOfBounds);
        }
        for (i, chunk) in bytes.chunks_exact(WORD_SIZE).enumerate() {
            let mut word = [0u8; WORD_SIZE];
            word.copy_from_slice(chunk);
            self.program_word(start + i * WORD_SIZE, word)?;
        }
        Ok(())
    }
}

/// The F4 has no flash ECC: programming an already programmed word can
/// clear more bits, which is what `MultiwriteNorFlash` promises.
impl<const SIZE: usize, const PAGE: usize> MultiwriteNorFlash for RamFlash<SIZE, PAGE> {}

#[cfg(test)]
mod tests {
    use super::*;

    type Small = RamFlash<64, 16>;

    #[test]
    fn nor_rules_erase_to_ff_and_writes_only_clear_bits() {
        let mut f = Small::new();
        assert!(f.bytes().iter().all(|&b| b == 0xFF));
        f.write(4, &[0x0F, 0xF0, 0x00, 0xFF]).unwrap();
        f.write(4, &[0xF3, 0xFF, 0xFF, 0x00]).unwrap();
        assert_eq!(&f.bytes()[4..8], &[0x03, 0xF0, 0x00, 0x00]);
        assert_eq!(f.stats().words_rewritten, 1);
        f.erase(0, 16).unwrap();
        assert!(f.bytes()[..16].iter().all(|&b| b == 0xFF));
        assert_eq!(f.write(2, &[0; 4]), Err(RamFlashError::NotAligned));
        assert_eq!(f.write(0, &[0; 3]), Err(RamFlashError::NotAligned));
        assert_eq!(f.write(64, &[0; 4]), Err(RamFlashError::OutOfBounds));
        assert_eq!(f.erase(8, 16), Err(RamFlashError::NotAligned));
        assert_eq!(f.erase(0, 80), Err(RamFlashError::OutOfBounds));
        let mut b = [0u8; 2];
        assert_eq!(f.read(63, &mut b), Err(RamFlashError::OutOfBounds));
    }

    #[test]
    fn clean_cut_stops_at_the_nth_word_and_everything_after_it() {
        let mut f = Small::new();
        f.cut_after(1, Cut::Clean);
        assert_eq!(f.write(0, &[0; 12]), Err(RamFlashError::PowerCut));
        assert_eq!(&f.bytes()[..4], &[0; 4]);
        assert_eq!(&f.bytes()[4..12], &[0xFF; 8]);
        assert!(!f.is_powered());
        let mut b = [0u8; 1];
        assert_eq!(f.read(0, &mut b), Err(RamFlashError::PowerCut));
        assert_eq!(f.erase(16, 32), Err(RamFlashError::PowerCut));
        f.power_on();
        assert_eq!(f.read(0, &mut b), Ok(()));
        assert_eq!(f.write(4, &[0; 4]), Ok(()));
    }

    #[test]
    fn torn_word_is_neither_old_nor_new() {
        let mut f = Small::new();
        f.cut_after(0, Cut::Torn);
        assert_eq!(f.write(0, &[0x00; 4]), Err(RamFlashError::PowerCut));
        assert_eq!(&f.bytes()[..4], &[0xAA; 4]);
    }

    #[test]
    fn random_cut_leaves_old_erased_and_garbage_bytes() {
        let mut f = RamFlash::<1024, 1024>::new();
        f.write(0, &[0; 1024]).unwrap();
        f.cut_after(0, Cut::Random(7));
        assert_eq!(f.erase(0, 1024), Err(RamFlashError::PowerCut));
        let old = f.bytes().iter().filter(|&&b| b == 0).count();
        let erased = f.bytes().iter().filter(|&&b| b == 0xFF).count();
        assert!(
            old > 200 && erased > 200 && old + erased < 1000,
            "{old} {erased}"
        );
        let mut g = Small::new();
        g.cut_after(0, Cut::Random(3));
        assert_eq!(g.write(0, &[0; 4]), Err(RamFlashError::PowerCut));
        assert_ne!(&g.bytes()[..4], &[0xFF; 4]);
        assert_ne!(&g.bytes()[..4], &[0; 4]);
    }

    #[test]
    fn torn_erase_leaves_half_a_page() {
        for (how, erased) in [(Cut::Torn, 0..8), (Cut::TornTail, 8..16)] {
            let mut f = Small::new();
            f.write(0, &[0; 16]).unwrap();
            f.cut_after(0, how);
            assert_eq!(f.erase(0, 16), Err(RamFlashError::PowerCut));
            for i in 0..16 {
                let want = if erased.contains(&i) { 0xFF } else { 0x00 };
                assert_eq!(f.bytes()[i], want, "{how:?} byte {i}");
            }
        }
    }
}
