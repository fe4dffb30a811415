//! Four int8 dot products at once with AVX-512 VNNI (`vpdpbusd`: 64 byte products summed
//! into sixteen i32 lanes in one instruction), for x86 companion computers that have it
//! (Intel since Ice Lake and Sapphire Rapids, AMD since Zen 4); chosen at run time by
//! [`super::dot_i8_x4`] before the AVX2 kernel. The same integers as the portable kernel
//! for every input (`firmware/tests/quant.rs` holds each kernel to it).
//!
//! Written by hand because no crate offers an exact int8 dot product on this instruction.
//! `vpdpbusd` multiplies unsigned bytes by signed ones and, unlike `vpmaddubsw`, never
//! saturates (each product fits 16 bits, four of them sum into an i32 lane). The weight
//! goes on the unsigned side with its sign bit flipped, w + 128 ∈ [0, 255], and the
//! activation stays signed, so
//!
//!   Σ x·w = Σ x·(w + 128) − 128 · Σ x,
//!
//! where Σ x is one more `vpdpbusd` (against ones) per activation chunk, shared by the four
//! rows. There is no exception for any weight (−128 included) and no per-row work outside
//! the loop. The last, partial chunk is a masked load (AVX-512 suppresses faults on masked
//! lanes): the activations' masked lanes read as zero, so their products vanish whatever
//! the weight lanes hold.

#![allow(unsafe_code)]

use core::arch::x86_64::{
    __m512i, __mmask64, _mm256_add_epi32, _mm512_castsi512_si256, _mm512_dpbusd_epi32, _mm512_extracti64x4_epi64,
    _mm512_loadu_si512, _mm512_maskz_loadu_epi8, _mm512_reduce_add_epi32, _mm512_set1_epi8, _mm512_setzero_si512,
    _mm512_xor_si512,
};

const LANES: usize = 64;

/// The mask of the chunk at `i` of a slice `n` long (`i < n`): all 64 lanes, or the first
/// `n − i`.
#[inline]
fn chunk_mask(i: usize, n: usize) -> __mmask64 {
    let left = n - i;
    if left >= LANES { !0 } else { (1u64 << left) - 1 }
}

/// The 64 bytes of `s` at `i`.
///
/// # Safety
/// `i + 64 ≤ s.len()`, and the CPU has AVX-512 F.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn load(s: &[u8], i: usize) -> __m512i {
    debug_assert!(i + LANES <= s.len());
    // SAFETY: the caller keeps `i + 64 ≤ s.len()`; loadu has no alignment requirement.
    unsafe { _mm512_loadu_si512(s.as_ptr().add(i).cast()) }
}

/// The bytes of `s` at `i..i + popcount(m)` (masked lanes zero).
///
/// # Safety
/// `i < s.len()`, `m` sets only lanes below `s.len() − i`, and the CPU has AVX-512 F and BW.
#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn load_masked(s: &[u8], i: usize, m: __mmask64) -> __m512i {
    debug_assert!(i + m.count_ones() as usize <= s.len());
    // SAFETY: `i < len`, so the pointer stays within the slice; a masked load reads only the
    // lanes its mask sets (all below `len − i`, by the caller) and suppresses faults on the
    // others; it has no alignment requirement.
    unsafe { _mm512_maskz_loadu_epi8(m, s.as_ptr().add(i).cast()) }
}

/// The four rows' accumulators over the first `n` bytes (at most every slice's length):
/// Σ x·(w + 128) in sixteen lanes each.
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn dots4(xb: &[u8], rows: [&[u8]; 4], n: usize) -> [__m512i; 4] {
    // Every load below stays within all five slices, whatever `n` the caller passes.
    let n = rows.iter().fold(n.min(xb.len()), |n, r| n.min(r.len()));
    let flip = _mm512_set1_epi8(i8::MIN);
    let z = _mm512_setzero_si512();
    let (mut a0, mut a1, mut a2, mut a3) = (z, z, z, z);
    let [r0, r1, r2, r3] = rows;
    let mut i = 0;
    // Whole chunks by plain loads (a masked byte load is slower), the last by a masked one.
    while i + LANES <= n {
        // SAFETY: `i + 64 ≤ n`, and `n` is at most each slice's length.
        let [xv, w0, w1, w2, w3] = unsafe { [load(xb, i), load(r0, i), load(r1, i), load(r2, i), load(r3, i)] };
        a0 = _mm512_dpbusd_epi32(a0, _mm512_xor_si512(w0, flip), xv);
        a1 = _mm512_dpbusd_epi32(a1, _mm512_xor_si512(w1, flip), xv);
        a2 = _mm512_dpbusd_epi32(a2, _mm512_xor_si512(w2, flip), xv);
        a3 = _mm512_dpbusd_epi32(a3, _mm512_xor_si512(w3, flip), xv);
        i += LANES;
    }
    if i < n {
        let m = chunk_mask(i, n);
        // SAFETY: `i < n`, and the mask sets lanes below `n − i` only.
        let [xv, w0, w1, w2, w3] = unsafe {
            [
                load_masked(xb, i, m),
                load_masked(r0, i, m),
                load_masked(r1, i, m),
                load_masked(r2, i, m),
                load_masked(r3, i, m),
            ]
        };
        a0 = _mm512_dpbusd_epi32(a0, _mm512_xor_si512(w0, flip), xv);
        a1 = _mm512_dpbusd_epi32(a1, _mm512_xor_si512(w1, flip), xv);
        a2 = _mm512_dpbusd_epi32(a2, _mm512_xor_si512(w2, flip), xv);
        a3 = _mm512_dpbusd_epi32(a3, _mm512_xor_si512(w3, flip), xv);
    }
    [a0, a1, a2, a3]
}

/// 128 · Σ x over the first `n` bytes (at most the slice's length), the offset every row's
/// sum carries.
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn offset(xb: &[u8], n: usize) -> i32 {
    let n = n.min(xb.len());
    let ones = _mm512_set1_epi8(1);
    let mut sx = _mm512_setzero_si512();
    let mut i = 0;
    while i < n {
        // SAFETY: `i < n ≤ len`, and the mask sets lanes below `n − i` only.
        sx = _mm512_dpbusd_epi32(sx, ones, unsafe { load_masked(xb, i, chunk_mask(i, n)) });
        i += LANES;
    }
    _mm512_reduce_add_epi32(sx).wrapping_mul(128)
}

/// The four i32 sums of four vectors' lanes, in order: each folded to 256 bits, then
/// reduced as the AVX2 kernel reduces its own.
#[inline]
#[target_feature(enable = "avx512f")]
fn hsum4(a: [__m512i; 4]) -> [i32; 4] {
    let half = |v: __m512i| _mm256_add_epi32(_mm512_castsi512_si256(v), _mm512_extracti64x4_epi64::<1>(v));
    super::avx2::hsum4(half(a[0]), half(a[1]), half(a[2]), half(a[3]))
}

/// The activations as bytes.
#[inline]
fn bytes(x: &[i8]) -> &[u8] {
    // SAFETY: i8 and u8 have one layout; the slice is only read.
    unsafe { core::slice::from_raw_parts(x.as_ptr().cast(), x.len()) }
}

/// [`super::dot_i8_x4`] on AVX-512 VNNI (rows of one length): each activation chunk is
/// loaded once for the four rows; every row is one `vpxord` and one `vpdpbusd` a chunk.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
pub(super) fn dot_i8_x4(x: &[i8], rows: [&[u8]; 4]) -> [i32; 4] {
    let n = rows.iter().fold(x.len(), |n, r| n.min(r.len()));
    let xb = bytes(x);
    // Every sum wraps modulo 2^32, as the portable kernel's i32 sum does, so the difference
    // equals it for any length.
    let off = offset(xb, n);
    hsum4(dots4(xb, rows, n)).map(|a| a.wrapping_sub(off))
}

/// [`super::dot_i8_rows`] on AVX-512 VNNI: `out.len()` rows of the row-major `w`, each
/// `x.len()` long. The caller has checked that `w` holds them all: a missing row would
/// give a wrong sum for its group (memory stays safe). The offset Σ x is taken
/// once for all rows; a last group of fewer than four rows repeats its last row.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
pub(super) fn dot_i8_rows(x: &[i8], w: &[u8], out: &mut [i32]) {
    let cols = x.len();
    debug_assert!(out.len() * cols <= w.len());
    let xb = bytes(x);
    let off = offset(xb, cols);
    for (g, o) in out.chunks_mut(4).enumerate() {
        let row = |k: usize| {
            let r = 4 * g + k.min(o.len() - 1);
            w.get(r * cols..(r + 1) * cols).unwrap_or(&[])
        };
        let rows = [row(0), row(1), row(2), row(3)];
        let n = rows.iter().fold(cols, |n, r| n.min(r.len()));
        let d = hsum4(dots4(xb, rows, n));
        for (y, d) in o.iter_mut().zip(d) {
            *y = d.wrapping_sub(off);
        }
    }
}
