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
    __m512i, __mmask64, _mm_add_epi32, _mm_storeu_si128, _mm256_add_epi32, _mm256_castsi256_si128,
    _mm256_extracti128_si256, _mm256_hadd_epi32, _mm512_castsi512_si256, _mm512_dpbusd_epi32,
    _mm512_extracti64x4_epi64, _mm512_loadu_si512, _mm512_maskz_loadu_epi8, _mm512_reduce_add_epi32, _mm512_set1_epi8,
    _mm512_setzero_si512, _mm512_xor_si512,
};

const LANES: usize = 64;

/// The mask of the chunk at `i` of a slice `n` long (`i < n`): all 64 lanes, or the first
/// `n − i`.
#[inline]
fn chunk_mask(i: usize, n: usize) -> __mmask64 {
    let left = n - i;
    if left >= LANES { !0 } else { (1u64 << left) - 1 }
}

/// The 64 bytes of `s` at `i` (`i + 64 ≤ s.len()`, checked by the callers' loop bounds).
#[inline]
#[target_feature(enable = "avx512f")]
fn load(s: &[u8], i: usize) -> __m512i {
    debug_assert!(i + LANES <= s.len());
    // SAFETY: `i + 64 <= s.len()` in every caller (the loops run over whole chunks below
    // `n ≤ s.len()`), and loadu has no alignment requirement.
    unsafe { _mm512_loadu_si512(s.as_ptr().add(i).cast()) }
}

/// The bytes of `s` at `i..i + popcount(m)` (masked lanes zero).
#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
fn load_masked(s: &[u8], i: usize, m: __mmask64) -> __m512i {
    debug_assert!(i + m.count_ones() as usize <= s.len());
    // SAFETY: the callers' masks cover lanes i..n with n ≤ s.len(); a masked load reads
    // only the lanes its mask sets and suppresses faults on the others, and it has no
    // alignment requirement. `i < n ≤ len`, so the pointer stays within the slice.
    unsafe { _mm512_maskz_loadu_epi8(m, s.as_ptr().add(i).cast()) }
}

/// The four rows' accumulators over the first `n` bytes (`n` ≤ every slice's length):
/// Σ x·(w + 128) in sixteen lanes each.
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn dots4(xb: &[u8], rows: [&[u8]; 4], n: usize) -> [__m512i; 4] {
    let flip = _mm512_set1_epi8(i8::MIN);
    let z = _mm512_setzero_si512();
    let (mut a0, mut a1, mut a2, mut a3) = (z, z, z, z);
    let [r0, r1, r2, r3] = rows;
    let mut i = 0;
    // Whole chunks by plain loads (a masked byte load is slower), the last by a masked one.
    while i + LANES <= n {
        let xv = load(xb, i);
        a0 = _mm512_dpbusd_epi32(a0, _mm512_xor_si512(load(r0, i), flip), xv);
        a1 = _mm512_dpbusd_epi32(a1, _mm512_xor_si512(load(r1, i), flip), xv);
        a2 = _mm512_dpbusd_epi32(a2, _mm512_xor_si512(load(r2, i), flip), xv);
        a3 = _mm512_dpbusd_epi32(a3, _mm512_xor_si512(load(r3, i), flip), xv);
        i += LANES;
    }
    if i < n {
        let m = chunk_mask(i, n);
        let xv = load_masked(xb, i, m);
        a0 = _mm512_dpbusd_epi32(a0, _mm512_xor_si512(load_masked(r0, i, m), flip), xv);
        a1 = _mm512_dpbusd_epi32(a1, _mm512_xor_si512(load_masked(r1, i, m), flip), xv);
        a2 = _mm512_dpbusd_epi32(a2, _mm512_xor_si512(load_masked(r2, i, m), flip), xv);
        a3 = _mm512_dpbusd_epi32(a3, _mm512_xor_si512(load_masked(r3, i, m), flip), xv);
    }
    [a0, a1, a2, a3]
}

/// 128 · Σ x over the first `n` bytes, the offset every row's sum carries.
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn offset(xb: &[u8], n: usize) -> i32 {
    let ones = _mm512_set1_epi8(1);
    let mut sx = _mm512_setzero_si512();
    let mut i = 0;
    while i < n {
        sx = _mm512_dpbusd_epi32(sx, ones, load_masked(xb, i, chunk_mask(i, n)));
        i += LANES;
    }
    _mm512_reduce_add_epi32(sx).wrapping_mul(128)
}

/// The four i32 sums of four vectors' lanes, in order.
#[inline]
#[target_feature(enable = "avx512f")]
fn hsum4(a: [__m512i; 4]) -> [i32; 4] {
    let half = |v: __m512i| _mm256_add_epi32(_mm512_castsi512_si256(v), _mm512_extracti64x4_epi64::<1>(v));
    let s = _mm256_hadd_epi32(_mm256_hadd_epi32(half(a[0]), half(a[1])), _mm256_hadd_epi32(half(a[2]), half(a[3])));
    let s = _mm_add_epi32(_mm256_castsi256_si128(s), _mm256_extracti128_si256::<1>(s));
    let mut out = [0i32; 4];
    // SAFETY: `out` is 16 bytes, storeu has no alignment requirement.
    unsafe { _mm_storeu_si128(out.as_mut_ptr().cast(), s) };
    out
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
    // The lane sums wrap like the portable kernel's i32 sum; the exact result fits i32
    // (|x·w| ≤ 2^14, rows shorter than 2^17), so the wrapped difference is exact too.
    let off = offset(xb, n);
    hsum4(dots4(xb, rows, n)).map(|a| a.wrapping_sub(off))
}

/// [`super::dot_i8_rows`] on AVX-512 VNNI: `out.len()` rows of the row-major `w`, each
/// `x.len()` long (the caller has checked that `w` holds them all). The offset Σ x is taken
/// once for all rows; a last group of fewer than four rows repeats its last row.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
pub(super) fn dot_i8_rows(x: &[i8], w: &[u8], out: &mut [i32]) {
    let cols = x.len();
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
