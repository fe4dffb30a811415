/* QEMU mps2-an386 (ARM Application Note 386, Cortex-M4 on the MPS2 board):
   4 MiB ZBT SSRAM1 at 0x00000000 holds the code, 4 MiB ZBT SSRAM2/3 at 0x20000000 the data. */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  RAM   : ORIGIN = 0x20000000, LENGTH = 4M
}
