/* QEMU mps2-an386 (Cortex-M4): 4 MiB ZBT SSRAM1 at 0 for code (vector table
   at 0), 4 MiB SSRAM2/3 at 0x2000_0000 for data. */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  RAM   : ORIGIN = 0x20000000, LENGTH = 4M
}
