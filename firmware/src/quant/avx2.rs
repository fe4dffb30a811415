//! Four int8 dot products at once at AVX2's int8 rate, for x86 companion computers (chosen
//! at run time by [`super::dot_i8_x4`]): the same integers as the portable kernel for every
//! input (`firmware/tests/quant.rs` checks them against each other). A single row
//! ([`super::dot_i8`]) stays with the compiler's AVX2 code of the portable kernel, which
//! measured as fast on the short rows of the convolutions.
//!
//! Written by hand because no crate offers an exact int8 dot product: `vpmaddubsw`
//! multiplies unsigned by signed bytes and saturates its pair sums. Both are avoided by
//! moving the activation's sign onto the weight: x·w = |x| · (sign(x)·w), with |x| ≤ 128
//! unsigned and sign(x)·w ∈ [−127, 127], so a pair sum is at most 2 · 128 · 127 = 32 512
//! and never saturates. The one weight whose negation overflows, −128, is detected in the
//! same pass and such a row is computed again by the portable kernel, so results stay
//! exact whatever the blob holds (the quantiser writes weights in [−127, 127]).

#![allow(unsafe_code)]

use core::arch::x86_64::{
    __m256i, _mm_add_epi32, _mm_cvtsi128_si32, _mm_shuffle_epi32, _mm_storeu_si128, _mm256_abs_epi8, _mm256_add_epi32,
    _mm256_castsi256_si128, _mm256_cmpeq_epi8, _mm256_extracti128_si256, _mm256_hadd_epi32, _mm256_loadu_si256,
    _mm256_madd_epi16, _mm256_maddubs_epi16, _mm256_or_si256, _mm256_set1_epi8, _mm256_set1_epi16,
    _mm256_setzero_si256, _mm256_sign_epi8, _mm256_testz_si256,
};

const LANES: usize = 32;

/// 32 bytes from `s` at `i` (`i + 32 ≤ s.len()`, checked by the callers' loop bounds).
#[inline]
#[target_feature(enable = "avx2")]
fn load(s: &[u8], i: usize) -> __m256i {
    debug_assert!(i + LANES <= s.len());
    // SAFETY: `i + 32 <= s.len()` in every caller (the loops run over whole 32-byte chunks
    // below `split`, or below a `stride` no longer than the slice), and loadu has no
    // alignment requirement.
    unsafe { _mm256_loadu_si256(s.as_ptr().add(i).cast()) }
}

#[inline]
#[target_feature(enable = "avx2")]
fn load_i8(s: &[i8], i: usize) -> __m256i {
    debug_assert!(i + LANES <= s.len());
    // SAFETY: as [`load`].
    unsafe { _mm256_loadu_si256(s.as_ptr().add(i).cast()) }
}

/// The sum of a vector's eight i32 lanes.
#[inline]
#[target_feature(enable = "avx2")]
fn hsum(v: __m256i) -> i32 {
    let s = _mm_add_epi32(_mm256_castsi256_si128(v), _mm256_extracti128_si256::<1>(v));
    let s = _mm_add_epi32(s, _mm_shuffle_epi32::<0b01_00_11_10>(s));
    let s = _mm_add_epi32(s, _mm_shuffle_epi32::<0b10_11_00_01>(s));
    _mm_cvtsi128_si32(s)
}

/// |x| · (sign(x)·w) for 32 byte pairs, summed into eight i32 lanes of `acc`; `bad`
/// collects the lanes where w = −128.
#[inline]
#[target_feature(enable = "avx2")]
fn step(acc: __m256i, bad: __m256i, ax: __m256i, x: __m256i, w: __m256i) -> (__m256i, __m256i) {
    let ones = _mm256_set1_epi16(1);
    let s = _mm256_sign_epi8(w, x);
    let pairs = _mm256_maddubs_epi16(ax, s);
    let acc = _mm256_add_epi32(acc, _mm256_madd_epi16(pairs, ones));
    (acc, _mm256_or_si256(bad, _mm256_cmpeq_epi8(w, _mm256_set1_epi8(i8::MIN))))
}

#[inline(always)]
fn tail(x: &[i8], w: &[u8], from: usize, n: usize) -> i32 {
    x[from..n].iter().zip(&w[from..n]).map(|(&a, &b)| a as i32 * (b as i8 as i32)).sum()
}

/// [`super::dot_i8_x4`] on AVX2 (rows of one length): each activation chunk is loaded and
/// its magnitude taken once for the four rows.
#[target_feature(enable = "avx2")]
pub(super) fn dot_i8_x4(x: &[i8], rows: [&[u8]; 4]) -> [i32; 4] {
    let n = rows.iter().fold(x.len(), |n, r| n.min(r.len()));
    let split = n - n % LANES;
    let z = _mm256_setzero_si256();
    let (mut a0, mut a1, mut a2, mut a3) = (z, z, z, z);
    let mut bad = z;
    let [r0, r1, r2, r3] = rows;
    let mut i = 0;
    while i < split {
        let xv = load_i8(x, i);
        let ax = _mm256_abs_epi8(xv);
        (a0, bad) = step(a0, bad, ax, xv, load(r0, i));
        (a1, bad) = step(a1, bad, ax, xv, load(r1, i));
        (a2, bad) = step(a2, bad, ax, xv, load(r2, i));
        (a3, bad) = step(a3, bad, ax, xv, load(r3, i));
        i += LANES;
    }
    if _mm256_testz_si256(bad, bad) == 0 {
        return rows.map(|r| super::dot_i8_portable(x, r));
    }
    [
        hsum(a0) + tail(x, r0, split, n),
        hsum(a1) + tail(x, r1, split, n),
        hsum(a2) + tail(x, r2, split, n),
        hsum(a3) + tail(x, r3, split, n),
    ]
}

/// The four i32 sums of four vectors' lanes, in order.
#[inline]
#[target_feature(enable = "avx2")]
pub(super) fn hsum4(a0: __m256i, a1: __m256i, a2: __m256i, a3: __m256i) -> [i32; 4] {
    let s = _mm256_hadd_epi32(_mm256_hadd_epi32(a0, a1), _mm256_hadd_epi32(a2, a3));
    let s = _mm_add_epi32(_mm256_castsi256_si128(s), _mm256_extracti128_si256::<1>(s));
    let mut out = [0i32; 4];
    // SAFETY: `out` is 16 bytes, storeu has no alignment requirement.
    unsafe { _mm_storeu_si128(out.as_mut_ptr().cast(), s) };
    out
}

/// |x| · (sign(x)·w) for 32 byte pairs, summed into eight i32 lanes of `acc` (no −128
/// check: the caller has ruled out −128 weights wherever an activation is negative).
#[inline]
#[target_feature(enable = "avx2")]
fn step_unchecked(acc: __m256i, ax: __m256i, x: __m256i, w: __m256i) -> __m256i {
    let pairs = _mm256_maddubs_epi16(ax, _mm256_sign_epi8(w, x));
    _mm256_add_epi32(acc, _mm256_madd_epi16(pairs, _mm256_set1_epi16(1)))
}

/// [`super::conv_dots_x4`] on AVX2: two patches at a time against the four rows, so each
/// weight chunk is loaded once for two patches and each patch chunk once for four rows
/// (eight accumulators). Exact only where no weight the patches meet with a negative
/// activation is −128; [`super::conv_dots_x4`] checks the weights before calling it.
/// `false` (nothing written) for a stride that is not whole chunks, rows shorter than it or
/// `out` too short for `cols`: the caller then takes the portable loop.
#[target_feature(enable = "avx2")]
pub(super) fn conv_dots_x4(
    patches: &[i8],
    stride: usize,
    cols: usize,
    rows: [&[u8]; 4],
    out: &mut [i32],
    bias: [i32; 4],
) -> bool {
    let chunks = stride / LANES;
    let n = cols.min(patches.len() / stride.max(1));
    let to = out.len() / 4;
    if chunks == 0 || chunks * LANES != stride || rows.iter().any(|r| r.len() < stride) || n > to {
        return false;
    }
    let mut put = |xx: usize, d: [i32; 4]| {
        for j in 0..4 {
            out[j * to + xx] = d[j].wrapping_add(bias[j]);
        }
    };
    let z = _mm256_setzero_si256();
    let mut xx = 0;
    while xx + 2 <= n {
        let (pa, pb) = (&patches[xx * stride..(xx + 1) * stride], &patches[(xx + 1) * stride..(xx + 2) * stride]);
        let (mut a, mut b) = ([z; 4], [z; 4]);
        for c in 0..chunks {
            let i = c * LANES;
            let (xa, xb) = (load_i8(pa, i), load_i8(pb, i));
            let (ya, yb) = (_mm256_abs_epi8(xa), _mm256_abs_epi8(xb));
            for j in 0..4 {
                let w = load(rows[j], i);
                a[j] = step_unchecked(a[j], ya, xa, w);
                b[j] = step_unchecked(b[j], yb, xb, w);
            }
        }
        put(xx, hsum4(a[0], a[1], a[2], a[3]));
        put(xx + 1, hsum4(b[0], b[1], b[2], b[3]));
        xx += 2;
    }
    if xx < n {
        let pa = &patches[xx * stride..(xx + 1) * stride];
        let mut a = [z; 4];
        for c in 0..chunks {
            let i = c * LANES;
            let xa = load_i8(pa, i);
            let ya = _mm256_abs_epi8(xa);
            for j in 0..4 {
                a[j] = step_unchecked(a[j], ya, xa, load(rows[j], i));
            }
        }
        put(xx, hsum4(a[0], a[1], a[2], a[3]));
    }
    true
}
