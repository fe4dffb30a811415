//! The firmware's `no_std` core on a Cortex-M4F (QEMU `mps2-an386`): the shipped int8 LSTM
//! (`models/policy_lstm.q8`) steps through its golden frames, camera images through the
//! int8 encoder for an end-to-end policy, and each output must equal the host's bit for bit
//! (`models/testdata/policy_lstm.golden.safetensors`, the int8 tensor). Prints the outputs'
//! agreement, the flash and RAM used (static data and the stack's high-water mark), then
//! exits through semihosting with status 0 only if every output matched.

#![no_std]
#![no_main]

use core::ptr::addr_of;

use cortex_m_rt::entry;
use cortex_m_semihosting::{debug, hprintln};
use crossroom_firmware::policy::{CONTROLS, ConvScratch, Policy};
use panic_semihosting as _;

/// The shipped blob, aligned like the host's heap buffers would be (the reader needs none).
#[repr(C, align(16))]
struct Aligned<T: ?Sized>(T);
static BLOB: &Aligned<[u8]> = &Aligned(*include_bytes!(concat!(env!("OUT_DIR"), "/policy.q8")));
/// Each golden frame as the policy takes it: RGB8 bytes, or f32 features (see `build.rs`).
static INPUT: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/input.bin"));
static EXPECTED: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/int8.f32"));

/// Feature width of a feature policy (MobileNetV2's pooled features).
const D: usize = 1280;
/// Pattern the unused stack is painted with, to find its high-water mark.
const PAINT: u32 = 0xdead_beef;

unsafe extern "C" {
    static __sdata: u32;
    static __edata: u32;
    static __sidata: u32;
    static __ebss: u32;
    static _stack_start: u32;
}

fn f32_at(bytes: &[u8], i: usize) -> f32 {
    let mut b = [0u8; 4];
    b.copy_from_slice(&bytes[4 * i..4 * i + 4]);
    f32::from_le_bytes(b)
}

#[inline(never)]
fn run(scratch: &mut ConvScratch) -> (usize, usize, f32) {
    let mut policy = match Policy::load(&BLOB.0) {
        Ok(p) => p,
        Err(e) => {
            hprintln!("the blob does not load: {:?}", e);
            debug::exit(debug::EXIT_FAILURE);
            return (0, 0, 0.0);
        }
    };
    let frames = EXPECTED.len() / (4 * CONTROLS);
    let (mut same, mut worst) = (0usize, 0.0f32);
    for t in 0..frames {
        let mut out = [0.0f32; CONTROLS];
        let stepped = match policy.image_size() {
            Some((w, h)) => {
                let n = w * h * 3;
                let Some(rgb) = INPUT.get(t * n..(t + 1) * n) else {
                    hprintln!("frame {}: the golden input ends", t);
                    debug::exit(debug::EXIT_FAILURE);
                    return (0, 0, 0.0);
                };
                policy.step_image(rgb, w, h, scratch, &mut out)
            }
            None => {
                let mut x = [0.0f32; D];
                for (k, v) in x.iter_mut().enumerate() {
                    *v = f32_at(INPUT, t * D + k);
                }
                policy.step(&x, &mut out)
            }
        };
        if let Err(e) = stepped {
            hprintln!("frame {}: {:?}", t, e);
            debug::exit(debug::EXIT_FAILURE);
            return (0, 0, 0.0);
        }
        for (c, got) in out.iter().enumerate() {
            let want = f32_at(EXPECTED, t * CONTROLS + c);
            if got.to_bits() == want.to_bits() {
                same += 1;
            } else {
                worst = worst.max((got - want).abs());
            }
        }
        if t == 0 {
            hprintln!("frame 0 output {:?}", out);
        }
    }
    (same, frames * CONTROLS, worst)
}

#[entry]
fn main() -> ! {
    // The convolution encoder's working memory (about 160 KB), static rather than on the
    // stack; cortex-m-rt hands `main` the one `&'static mut` to it.
    static mut SCRATCH: ConvScratch = ConvScratch::new();
    // Paint the free stack below us, so that its deepest use shows afterwards.
    let ebss = addr_of!(__ebss) as usize;
    let sp = cortex_m::register::msp::read() as usize;
    let mut p = (ebss + 3) & !3;
    while p + 1024 < sp {
        unsafe { (p as *mut u32).write_volatile(PAINT) };
        p += 4;
    }
    let (same, total, worst) = run(SCRATCH);
    let top = addr_of!(_stack_start) as usize;
    let mut low = (ebss + 3) & !3;
    while low < sp && unsafe { (low as *const u32).read_volatile() } == PAINT {
        low += 4;
    }
    let (sdata, edata, sidata) = (addr_of!(__sdata) as usize, addr_of!(__edata) as usize, addr_of!(__sidata) as usize);
    hprintln!("outputs equal to the host's bit for bit: {}/{}", same, total);
    let flash = sidata + (edata - sdata);
    let data = BLOB.0.len() + INPUT.len() + EXPECTED.len();
    hprintln!(
        "flash used: {} bytes: {} of code and constants, the {}-byte blob, the {}-byte golden set",
        flash,
        flash - data,
        BLOB.0.len(),
        INPUT.len() + EXPECTED.len()
    );
    hprintln!("RAM used: {} bytes static, {} bytes stack high-water", ebss - 0x2000_0000, top - low);
    if same == total && total > 0 {
        hprintln!("OK");
        debug::exit(debug::EXIT_SUCCESS);
    } else {
        hprintln!("FAIL: largest difference {}", worst);
        debug::exit(debug::EXIT_FAILURE);
    }
    // Without a semihosting host the exit returns: wait here.
    loop {
        cortex_m::asm::wfi();
    }
}
