/* STM32F411CE: 512 KiB flash, 128 KiB SRAM (one block at 0x2000_0000).
   The image budget is far smaller (64 KiB flash, 16 KiB static RAM);
   `cargo xtask size` enforces it. */
MEMORY
{
  FLASH : ORIGIN = 0x08000000, LENGTH = 512K
  RAM   : ORIGIN = 0x20000000, LENGTH = 128K
}
