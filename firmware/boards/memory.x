/* STM32F411CE: 512 KiB flash, 128 KiB SRAM (one block at 0x2000_0000).
   The image budget is far smaller (64 KiB flash, 16 KiB static RAM);
   `cargo xtask size` enforces it. */
MEMORY
{
  FLASH : ORIGIN = 0x08000000, LENGTH = 512K
  RAM   : ORIGIN = 0x20000000, LENGTH = 128K
}

/* Flash sectors 1-3 (0x0800_4000..0x0801_0000, 16 KiB each) hold the
   configuration store (navi_store::STM32F411_STORE_SECTORS): code starts at
   sector 4, so flashing a new image never erases the stored configuration.
   Sector 0 keeps the vector table. */
_stext = ORIGIN(FLASH) + 0x10000;
