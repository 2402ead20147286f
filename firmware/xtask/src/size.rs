//! `cargo xtask size`: build both board images (joint: `release`, master:
//! `master`, the size profile) and report their
//! flash and static RAM use, failing when one is over budget.
//!
//! Output is one line per image (CI greps it), then the same numbers as
//! the Markdown table of `firmware/boards/README.md` ("Size budget"), ready
//! to paste:
//!
//! ```text
//! image joint-board flash 23456 ram 4096
//! image master-board flash 34567 ram 8192
//!
//! | image          | flash (bytes) | of 64 KiB | static RAM (bytes) | of 16 KiB |
//! |----------------|---------------|-----------|--------------------|-----------|
//! | `joint-board`  | 23456         | 36 %      | 4096               | 25 %      |
//! | `master-board` | 34567         | 53 %      | 8192               | 50 %      |
//! ```
//!
//! flash = text + data (everything the image loads: vector table, code,
//! read-only data and the initial values of `.data`), ram = data + bss (all
//! statically allocated RAM, including `.uninit` such as the defmt-rtt
//! buffer; the stack is not counted). The numbers come from the ELF section
//! headers, read here directly (ELF32 little-endian is a fixed, small format),
//! so neither `arm-none-eabi-size` nor an ELF crate is needed; they equal
//! Berkeley `arm-none-eabi-size`'s `text + data` and `data + bss` columns.

use std::fmt;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Flash budget per image (issue 4).
pub const FLASH_BUDGET_BYTES: u64 = 64 * 1024;
/// Static RAM budget per image (issue 4).
pub const RAM_BUDGET_BYTES: u64 = 16 * 1024;

/// The board images, as binary names of the boards workspace, with the
/// cargo profile each is built with (`firmware/boards/Cargo.toml`: the
/// master image is built for size, the joint image keeps its step
/// interrupt fast).
const IMAGES: [(&str, &str); 2] = [("joint-board", "release"), ("master-board", "master")];
const TARGET: &str = "thumbv7em-none-eabihf";

/// Build both images, print one size line each, fail if one is over budget.
pub fn run() -> Result<(), String> {
    let boards_dir = boards_dir();
    let target_dir = match std::env::var_os("CARGO_TARGET_DIR") {
        Some(dir) => std::env::current_dir()
            .map_err(|e| format!("cannot read the current directory: {e}"))?
            .join(dir),
        None => boards_dir.join("target"),
    };
    build_images(&boards_dir, &target_dir)?;

    let mut over_budget = Vec::new();
    let mut measured = Vec::new();
    for (name, profile) in IMAGES {
        let elf_path = target_dir.join(TARGET).join(profile).join(name);
        let bytes = std::fs::read(&elf_path)
            .map_err(|e| format!("cannot read image {}: {e}", elf_path.display()))?;
        let sizes = measure_elf(&bytes).map_err(|e| format!("{}: {e}", elf_path.display()))?;
        println!(
            "image {name} flash {} ram {}",
            sizes.flash_bytes, sizes.ram_bytes
        );
        if let Err(e) = sizes.check_budget() {
            over_budget.push(format!("{name}: {e}"));
        }
        measured.push((name, sizes));
    }
    println!();
    print!("{}", markdown_table(&measured));
    if over_budget.is_empty() {
        Ok(())
    } else {
        Err(over_budget.join("; "))
    }
}

/// The README's size table for `images` (name, sizes); percentages of the
/// budget, rounded up so a table never shows more room than there is.
pub fn markdown_table(images: &[(&str, ImageSizes)]) -> String {
    let pct = |used: u64, budget: u64| (used * 100).div_ceil(budget);
    let mut out = String::from(
        "| image          | flash (bytes) | of 64 KiB | static RAM (bytes) | of 16 KiB |\n\
         |----------------|---------------|-----------|--------------------|-----------|\n",
    );
    for (name, s) in images {
        let name = format!("`{name}`");
        let flash_pct = format!("{} %", pct(s.flash_bytes, FLASH_BUDGET_BYTES));
        let ram_pct = format!("{} %", pct(s.ram_bytes, RAM_BUDGET_BYTES));
        out.push_str(&format!(
            "| {name:<14} | {:<13} | {flash_pct:<9} | {:<18} | {ram_pct:<9} |\n",
            s.flash_bytes, s.ram_bytes
        ));
    }
    out
}

/// firmware/boards, found from this crate's own location so the task works
/// from any directory.
fn boards_dir() -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../boards");
    // Canonical only for readable messages; the joined path works as well.
    dir.canonicalize().unwrap_or(dir)
}

/// `--remap-path-prefix` flags that shorten the source paths kept in the
/// images (panic locations of embassy, postcard, ...: about 1.3 KiB of
/// `/root/.cargo/registry/src/index.crates.io-.../` and checkout prefixes
/// in the master image). They also make the image independent of where
/// the checkout and the cargo home are, so every machine measures the same.
pub fn remap_flags(cargo_home: &Path, firmware_dir: &Path) -> Vec<String> {
    let mut prefixes = Vec::new();
    if let Ok(entries) = std::fs::read_dir(cargo_home.join("registry").join("src")) {
        let mut dirs: Vec<PathBuf> = entries.filter_map(|e| e.ok()).map(|e| e.path()).collect();
        dirs.sort();
        prefixes.extend(dirs);
    }
    prefixes.push(cargo_home.join("git").join("checkouts"));
    prefixes.push(firmware_dir.to_path_buf());
    prefixes
        .iter()
        .map(|p| format!("--remap-path-prefix={}/=", p.display()))
        .collect()
}

fn cargo_home() -> PathBuf {
    if let Some(home) = std::env::var_os("CARGO_HOME") {
        return PathBuf::from(home);
    }
    let home = std::env::var_os("HOME").unwrap_or_else(|| "/".into());
    PathBuf::from(home).join(".cargo")
}

fn build_images(boards_dir: &Path, target_dir: &Path) -> Result<(), String> {
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let firmware_dir = boards_dir.parent().unwrap_or(boards_dir);
    let flags = remap_flags(&cargo_home(), firmware_dir);
    let rustflags = format!(
        "build.rustflags=[{}]",
        flags
            .iter()
            .map(|f| format!("{f:?}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    for (name, profile) in IMAGES {
        let mut cmd = Command::new(&cargo);
        // Run inside the boards workspace so its .cargo/config.toml applies;
        // target and target dir are still explicit so the ELF paths are known.
        cmd.current_dir(boards_dir)
            .args(["build", "--profile", profile, "--target", TARGET])
            .args(["--config", &rustflags])
            .arg("--target-dir")
            .arg(target_dir)
            .args(["-p", name]);
        // The joint image's address comes from NAVI_JOINT_INDEX; every index
        // builds the same code, so size joint 0 unless the caller chose one.
        if std::env::var_os("NAVI_JOINT_INDEX").is_none() {
            cmd.env("NAVI_JOINT_INDEX", "0");
        }
        let status = cmd
            .status()
            .map_err(|e| format!("cannot start cargo to build the board images: {e}"))?;
        if !status.success() {
            return Err(format!(
                "building {name} in {} failed ({status})",
                boards_dir.display()
            ));
        }
    }
    Ok(())
}

/// Flash and static RAM of one image, in bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageSizes {
    pub flash_bytes: u64,
    pub ram_bytes: u64,
}

impl ImageSizes {
    /// Both budgets at once, so one report names every excess.
    pub fn check_budget(&self) -> Result<(), BudgetError> {
        let flash_over = self.flash_bytes > FLASH_BUDGET_BYTES;
        let ram_over = self.ram_bytes > RAM_BUDGET_BYTES;
        if flash_over || ram_over {
            Err(BudgetError {
                sizes: *self,
                flash_over,
                ram_over,
            })
        } else {
            Ok(())
        }
    }
}

/// An image over its flash and/or RAM budget.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BudgetError {
    pub sizes: ImageSizes,
    pub flash_over: bool,
    pub ram_over: bool,
}

impl fmt::Display for BudgetError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut sep = "";
        if self.flash_over {
            write!(
                f,
                "flash {} bytes over the {FLASH_BUDGET_BYTES}-byte budget by {}",
                self.sizes.flash_bytes,
                self.sizes.flash_bytes - FLASH_BUDGET_BYTES
            )?;
            sep = ", ";
        }
        if self.ram_over {
            write!(
                f,
                "{sep}static RAM {} bytes over the {RAM_BUDGET_BYTES}-byte budget by {}",
                self.sizes.ram_bytes,
                self.sizes.ram_bytes - RAM_BUDGET_BYTES
            )?;
        }
        Ok(())
    }
}

/// Why an ELF file could not be measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ElfError {
    /// Shorter than the 52-byte ELF32 header.
    TooShort { len: usize },
    /// Does not start with 0x7f 'E' 'L' 'F'.
    NotElf,
    /// Not ELF32 (class byte is not 1): the boards are 32-bit Cortex-M.
    NotElf32 { class: u8 },
    /// Not little-endian (data byte is not 1).
    NotLittleEndian { data: u8 },
    /// Section header entries smaller than the 40 bytes ELF32 defines.
    BadSectionHeaderSize { entsize: u16 },
    /// The section header table runs past the end of the file.
    SectionTableOutOfFile { offset: u64, end: u64, len: usize },
}

impl fmt::Display for ElfError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::TooShort { len } => {
                write!(f, "file is {len} bytes, shorter than an ELF32 header (52)")
            }
            Self::NotElf => write!(f, "not an ELF file (bad magic)"),
            Self::NotElf32 { class } => {
                write!(
                    f,
                    "ELF class {class}, expected 1 (32-bit): not a Cortex-M image?"
                )
            }
            Self::NotLittleEndian { data } => {
                write!(f, "ELF data encoding {data}, expected 1 (little-endian)")
            }
            Self::BadSectionHeaderSize { entsize } => {
                write!(
                    f,
                    "section header entry size {entsize}, expected at least 40"
                )
            }
            Self::SectionTableOutOfFile { offset, end, len } => write!(
                f,
                "section headers at {offset}..{end} run past the end of the {len}-byte file"
            ),
        }
    }
}

const SHT_NOBITS: u32 = 8;
const SHF_WRITE: u32 = 0x1;
const SHF_ALLOC: u32 = 0x2;
const ELF32_HEADER_BYTES: usize = 52;
const ELF32_SECTION_HEADER_BYTES: usize = 40;

/// One section header, reduced to what sizing needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Section {
    pub kind: u32,
    pub flags: u32,
    pub size_bytes: u64,
}

/// Sum sections the way Berkeley `size` does: allocated sections with file
/// contents go to flash (code, rodata, `.data` initial values), allocated
/// writable sections occupy RAM (`.data`, `.bss`, `.uninit`). Non-allocated
/// sections (debug info, `.defmt` strings) cost nothing on the chip.
pub fn sum_sections(sections: impl IntoIterator<Item = Section>) -> ImageSizes {
    let mut sizes = ImageSizes {
        flash_bytes: 0,
        ram_bytes: 0,
    };
    for s in sections {
        if s.flags & SHF_ALLOC == 0 {
            continue;
        }
        if s.kind != SHT_NOBITS {
            sizes.flash_bytes += s.size_bytes;
        }
        if s.flags & SHF_WRITE != 0 {
            sizes.ram_bytes += s.size_bytes;
        }
    }
    sizes
}

/// Read the section headers of an ELF32 little-endian file.
pub fn elf32_sections(bytes: &[u8]) -> Result<Vec<Section>, ElfError> {
    if bytes.len() < ELF32_HEADER_BYTES {
        return Err(ElfError::TooShort { len: bytes.len() });
    }
    if bytes.get(..4) != Some(b"\x7fELF".as_slice()) {
        return Err(ElfError::NotElf);
    }
    let class = bytes.get(4).copied().unwrap_or(0);
    if class != 1 {
        return Err(ElfError::NotElf32 { class });
    }
    let data = bytes.get(5).copied().unwrap_or(0);
    if data != 1 {
        return Err(ElfError::NotLittleEndian { data });
    }
    // Header length was checked above, so these reads are in bounds.
    let shoff = u64::from(le_u32(bytes, 0x20).unwrap_or(0));
    let entsize = le_u16(bytes, 0x2e).unwrap_or(0);
    let count = le_u16(bytes, 0x30).unwrap_or(0);
    if count == 0 {
        return Ok(Vec::new());
    }
    if usize::from(entsize) < ELF32_SECTION_HEADER_BYTES {
        return Err(ElfError::BadSectionHeaderSize { entsize });
    }
    let end = shoff + u64::from(entsize) * u64::from(count);
    if end > bytes.len() as u64 {
        return Err(ElfError::SectionTableOutOfFile {
            offset: shoff,
            end,
            len: bytes.len(),
        });
    }
    let mut sections = Vec::with_capacity(usize::from(count));
    for i in 0..usize::from(count) {
        // In bounds: the whole table was checked against the file length.
        let at = shoff as usize + i * usize::from(entsize);
        sections.push(Section {
            kind: le_u32(bytes, at + 4).unwrap_or(0),
            flags: le_u32(bytes, at + 8).unwrap_or(0),
            size_bytes: u64::from(le_u32(bytes, at + 20).unwrap_or(0)),
        });
    }
    Ok(sections)
}

/// Flash and static RAM of an ELF32 image.
pub fn measure_elf(bytes: &[u8]) -> Result<ImageSizes, ElfError> {
    elf32_sections(bytes).map(sum_sections)
}

fn le_u16(bytes: &[u8], at: usize) -> Option<u16> {
    let b = bytes.get(at..at.checked_add(2)?)?;
    Some(u16::from_le_bytes([b[0], b[1]]))
}

fn le_u32(bytes: &[u8], at: usize) -> Option<u32> {
    let b = bytes.get(at..at.checked_add(4)?)?;
    Some(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

#[cfg(test)]
mod tests {
    use super::*;

    const SHT_PROGBITS: u32 = 1;
    const SHF_EXEC: u32 = 0x4;

    /// A minimal ELF32 LE file: header, then the section header table.
    fn elf_with(sections: &[Section]) -> Vec<u8> {
        let mut out = vec![0u8; ELF32_HEADER_BYTES];
        out[..4].copy_from_slice(b"\x7fELF");
        out[4] = 1; // ELFCLASS32
        out[5] = 1; // ELFDATA2LSB
        out[0x20..0x24].copy_from_slice(&(ELF32_HEADER_BYTES as u32).to_le_bytes());
        out[0x2e..0x30].copy_from_slice(&(ELF32_SECTION_HEADER_BYTES as u16).to_le_bytes());
        out[0x30..0x32].copy_from_slice(&(sections.len() as u16).to_le_bytes());
        for s in sections {
            let mut sh = [0u8; ELF32_SECTION_HEADER_BYTES];
            sh[4..8].copy_from_slice(&s.kind.to_le_bytes());
            sh[8..12].copy_from_slice(&s.flags.to_le_bytes());
            sh[20..24].copy_from_slice(&(s.size_bytes as u32).to_le_bytes());
            out.extend_from_slice(&sh);
        }
        out
    }

    fn sec(kind: u32, flags: u32, size_bytes: u64) -> Section {
        Section {
            kind,
            flags,
            size_bytes,
        }
    }

    /// The layout of a cortex-m-rt image: vector table, text, rodata, data,
    /// bss, uninit, plus non-allocated defmt and debug sections.
    fn typical_image() -> Vec<Section> {
        vec![
            sec(0, 0, 0), // the null section
            sec(SHT_PROGBITS, SHF_ALLOC, 408),
            sec(SHT_PROGBITS, SHF_ALLOC | SHF_EXEC, 24_064),
            sec(SHT_PROGBITS, SHF_ALLOC, 4_264),
            sec(SHT_PROGBITS, SHF_ALLOC | SHF_WRITE, 320),
            sec(SHT_NOBITS, SHF_ALLOC | SHF_WRITE, 2_120),
            sec(SHT_NOBITS, SHF_ALLOC | SHF_WRITE, 1_024),
            sec(SHT_PROGBITS, 0, 145),
            sec(SHT_PROGBITS, 0, 393_241),
        ]
    }

    #[test]
    fn sums_like_berkeley_size() {
        // arm-none-eabi-size printed text 28736 data 320 bss 3144 for this
        // section list: flash = 28736 + 320, ram = 320 + 3144.
        let sizes = sum_sections(typical_image());
        assert_eq!(sizes.flash_bytes, 28_736 + 320);
        assert_eq!(sizes.ram_bytes, 320 + 3_144);
    }

    #[test]
    fn parses_section_headers_from_bytes() {
        let bytes = elf_with(&typical_image());
        assert_eq!(elf32_sections(&bytes), Ok(typical_image()));
        assert_eq!(
            measure_elf(&bytes),
            Ok(ImageSizes {
                flash_bytes: 29_056,
                ram_bytes: 3_464
            })
        );
    }

    #[test]
    fn rejects_malformed_files() {
        assert_eq!(measure_elf(b"\x7fELF"), Err(ElfError::TooShort { len: 4 }));
        let mut bytes = elf_with(&typical_image());
        bytes[4] = 2;
        assert_eq!(measure_elf(&bytes), Err(ElfError::NotElf32 { class: 2 }));
        let mut bytes = elf_with(&typical_image());
        bytes[5] = 2;
        assert_eq!(
            measure_elf(&bytes),
            Err(ElfError::NotLittleEndian { data: 2 })
        );
        let mut bytes = elf_with(&typical_image());
        bytes[0] = b'X';
        assert_eq!(measure_elf(&bytes), Err(ElfError::NotElf));
        let mut bytes = elf_with(&typical_image());
        bytes.truncate(bytes.len() - 1);
        assert_eq!(
            measure_elf(&bytes),
            Err(ElfError::SectionTableOutOfFile {
                offset: 52,
                end: 52 + 9 * 40,
                len: 52 + 9 * 40 - 1
            })
        );
        let mut bytes = elf_with(&typical_image());
        bytes[0x2e] = 8;
        assert_eq!(
            measure_elf(&bytes),
            Err(ElfError::BadSectionHeaderSize { entsize: 8 })
        );
    }

    #[test]
    fn budget_is_inclusive_and_names_each_excess() {
        let at_limit = ImageSizes {
            flash_bytes: FLASH_BUDGET_BYTES,
            ram_bytes: RAM_BUDGET_BYTES,
        };
        assert_eq!(at_limit.check_budget(), Ok(()));

        let flash_over = ImageSizes {
            flash_bytes: FLASH_BUDGET_BYTES + 1,
            ..at_limit
        };
        let err = flash_over.check_budget().unwrap_err();
        assert!(err.flash_over && !err.ram_over);
        assert_eq!(
            err.to_string(),
            "flash 65537 bytes over the 65536-byte budget by 1"
        );

        let both_over = ImageSizes {
            flash_bytes: FLASH_BUDGET_BYTES + 10,
            ram_bytes: RAM_BUDGET_BYTES + 20,
        };
        let msg = both_over.check_budget().unwrap_err().to_string();
        assert!(
            msg.contains("flash 65546") && msg.contains("static RAM 16404"),
            "{msg}"
        );
    }

    #[test]
    fn markdown_table_has_the_readme_layout() {
        let t = markdown_table(&[
            (
                "joint-board",
                ImageSizes {
                    flash_bytes: 31_300,
                    ram_bytes: 2_172,
                },
            ),
            (
                "master-board",
                ImageSizes {
                    flash_bytes: 65_536,
                    ram_bytes: 1,
                },
            ),
        ]);
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines.len(), 4);
        assert!(lines.iter().all(|l| l.len() == lines[0].len()), "{t}");
        assert_eq!(
            lines[2],
            "| `joint-board`  | 31300         | 48 %      | 2172               | 14 %      |"
        );
        // Rounded up: a full budget shows 100 %, one byte shows 1 %.
        assert_eq!(
            lines[3],
            "| `master-board` | 65536         | 100 %     | 1                  | 1 %       |"
        );
    }
}
