//! Int8 dot products at AVX2's int8 rate, for x86 companion computers (chosen at run time
//! by [`super::dot_i8_x4`] and [`super::dot_i8_rows`]), and the LSTM gates'
//! requantisation eight gates at a time ([`super::gate_preactivations`]): the same integers
//! as the portable code for every input (`firmware/tests/quant.rs` checks them against
//! each other). A single row ([`super::dot_i8`]) stays with the compiler's AVX2 code of the
//! portable kernel, which measured as fast on the short rows of the convolutions.
//!
//! Written by hand because no crate offers an exact int8 dot product: `vpmaddubsw`
//! multiplies unsigned by signed bytes and saturates its pair sums. Both are avoided by
//! moving the activation's sign onto the weight: x·w = |x| · (sign(x)·w), with |x| ≤ 128
//! unsigned and sign(x)·w ∈ [−127, 127], so a pair sum is at most 2 · 128 · 127 = 32 512
//! and never saturates. The one weight whose negation overflows, −128, is handled two ways:
//! the four-row kernel detects it in the same pass and computes such a row again by the
//! portable kernel; the matrix kernel runs only on matrices known to hold none
//! ([`super::WeightRows`] scans once, when the policy is loaded; the quantiser writes
//! weights in [−127, 127]), so its inner loop has no check.

#![allow(unsafe_code)]

use core::arch::x86_64::{
    __m256i, _mm_add_epi32, _mm_cvtsi128_si32, _mm_shuffle_epi32, _mm_storeu_si128, _mm256_abs_epi8, _mm256_add_epi32,
    _mm256_add_epi64, _mm256_and_si256, _mm256_blend_epi32, _mm256_blendv_epi8, _mm256_castsi256_si128,
    _mm256_cmpeq_epi8, _mm256_cmpgt_epi32, _mm256_cmpgt_epi64, _mm256_extracti128_si256, _mm256_hadd_epi32,
    _mm256_loadu_si256, _mm256_madd_epi16, _mm256_maddubs_epi16, _mm256_min_epi32, _mm256_movemask_epi8,
    _mm256_mul_epi32, _mm256_or_si256, _mm256_set1_epi8, _mm256_set1_epi16, _mm256_set1_epi32, _mm256_set1_epi64x,
    _mm256_setzero_si256, _mm256_sign_epi8, _mm256_slli_epi64, _mm256_sllv_epi64, _mm256_srli_epi64, _mm256_srlv_epi64,
    _mm256_storeu_si256, _mm256_sub_epi64, _mm256_testz_si256, _mm256_xor_si256,
};

/// Bytes a vector holds.
pub(super) const LANES: usize = 32;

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
/// `out` too short for the `patches.len() / stride` patches: the caller then takes the
/// portable loop.
#[target_feature(enable = "avx2")]
pub(super) fn conv_dots_x4(patches: &[i8], stride: usize, rows: [&[u8]; 4], out: &mut [i32], bias: [i32; 4]) -> bool {
    let chunks = stride / LANES;
    let n = patches.len() / stride.max(1);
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

/// Lanes `32 − k..32` of the 32 bytes from `k` on: the last chunk's mask for a tail of `k`.
static TAIL_MASK: [u8; 2 * LANES] = {
    let mut m = [0u8; 2 * LANES];
    let mut i = LANES;
    while i < 2 * LANES {
        m[i] = 0xFF;
        i += 1;
    }
    m
};

/// [`super::dot_i8_rows`] on AVX2 for a matrix without −128 weights (the caller has
/// checked, so the inner loop needs no check): `out.len()` rows of the row-major `w`, each
/// `x.len()` long, `x.len() ≥ 32`. The caller has checked that `w` holds them all (a
/// missing row would give a wrong sum for its group; memory stays safe). Each activation
/// chunk is loaded and its magnitude taken once for four rows; a row's tail is the row's
/// last 32 bytes, the activations that an earlier chunk already counted masked to zero, so
/// no row ends in a scalar loop. A last group of fewer than four rows repeats its last row.
#[target_feature(enable = "avx2")]
pub(super) fn dot_i8_rows_min_free(x: &[i8], w: &[u8], out: &mut [i32]) {
    let cols = x.len();
    debug_assert!(cols >= LANES && out.len() * cols <= w.len());
    if cols < LANES {
        return;
    }
    let split = cols - cols % LANES;
    let rem = cols % LANES;
    let last = cols - LANES;
    // The tail's activations with the lanes below `LANES − rem` (already counted) zeroed:
    // their products vanish whatever the weights hold.
    let (xt, axt) = {
        let m = load(&TAIL_MASK, rem);
        let xt = _mm256_and_si256(load_i8(x, last), m);
        (xt, _mm256_abs_epi8(xt))
    };
    let z = _mm256_setzero_si256();
    for (g, o) in out.chunks_mut(4).enumerate() {
        let row = |k: usize| {
            let r = 4 * g + k.min(o.len() - 1);
            w.get(r * cols..(r + 1) * cols).unwrap_or(&[])
        };
        let [r0, r1, r2, r3] = [row(0), row(1), row(2), row(3)];
        if [r0, r1, r2, r3].iter().any(|r| r.len() < cols) {
            // Not reached when the caller's check holds; keeps every load in bounds.
            return;
        }
        let (mut a0, mut a1, mut a2, mut a3) = (z, z, z, z);
        let mut i = 0;
        while i < split {
            let xv = load_i8(x, i);
            let ax = _mm256_abs_epi8(xv);
            a0 = step_unchecked(a0, ax, xv, load(r0, i));
            a1 = step_unchecked(a1, ax, xv, load(r1, i));
            a2 = step_unchecked(a2, ax, xv, load(r2, i));
            a3 = step_unchecked(a3, ax, xv, load(r3, i));
            i += LANES;
        }
        if rem > 0 {
            a0 = step_unchecked(a0, axt, xt, load(r0, last));
            a1 = step_unchecked(a1, axt, xt, load(r1, last));
            a2 = step_unchecked(a2, axt, xt, load(r2, last));
            a3 = step_unchecked(a3, axt, xt, load(r3, last));
        }
        // Element by element: a copy of a run-time length is a `memcpy` call.
        for (y, d) in o.iter_mut().zip(hsum4(a0, a1, a2, a3)) {
            *y = d;
        }
    }
}

/// `round(x · m · 2^−31 · 2^−shift)` in the four 64-bit lanes of `x` and `m` (their low
/// 32 bits, signed), for right shifts `t = 31 + shift` in 1..=62 (`t` in the lanes' low 32
/// bits): [`super::Multiplier::apply`] before its clamp, rounding half away from zero on
/// the magnitude.
#[inline]
#[target_feature(enable = "avx2")]
fn apply4(x: __m256i, m: __m256i, t: __m256i) -> __m256i {
    let z = _mm256_setzero_si256();
    let t = _mm256_and_si256(t, _mm256_set1_epi64x(0xFFFF_FFFF));
    let prod = _mm256_mul_epi32(x, m);
    let sign = _mm256_cmpgt_epi64(z, prod);
    let mag = _mm256_sub_epi64(_mm256_xor_si256(prod, sign), sign);
    let half = _mm256_sllv_epi64(_mm256_set1_epi64x(1), _mm256_sub_epi64(t, _mm256_set1_epi64x(1)));
    let r = _mm256_srlv_epi64(_mm256_add_epi64(mag, half), t);
    _mm256_sub_epi64(_mm256_xor_si256(r, sign), sign)
}

/// The four 64-bit lanes of `v` clamped to `lo..=hi`.
#[inline]
#[target_feature(enable = "avx2")]
fn clamp4(v: __m256i, lo: i64, hi: i64) -> __m256i {
    let (lo, hi) = (_mm256_set1_epi64x(lo), _mm256_set1_epi64x(hi));
    let v = _mm256_blendv_epi8(v, hi, _mm256_cmpgt_epi64(v, hi));
    _mm256_blendv_epi8(v, lo, _mm256_cmpgt_epi64(lo, v))
}

/// [`super::gate_preactivations`] on AVX2, eight gates at a time: the two paths'
/// products in 64-bit lanes (even gates, then odd), rounded and clamped as
/// [`super::Multiplier::apply`] does, summed and saturated to i16. Returns how many gates
/// it wrote, from the first: it stops before a group whose tables run short or whose
/// shifts need [`super::Multiplier::apply`]'s left-shift path (31 + shift ≤ 0), and the
/// caller does the rest one gate at a time. `ax`, `ah` and `out` are one length.
#[target_feature(enable = "avx2")]
pub(super) fn gate_preactivations(ax: &[i32], ah: &[i32], t: super::GateTables<'_>, out: &mut [i16]) -> usize {
    const G: usize = 8;
    let n = out.len().min(ax.len()).min(ah.len());
    let tables = [t.bias, t.mult_x, t.shift_x, t.mult_h, t.shift_h];
    let (c31, c62, one) = (_mm256_set1_epi32(31), _mm256_set1_epi32(62), _mm256_set1_epi32(1));
    let mut g = 0;
    while g + G <= n && tables.iter().all(|t| t.len() >= 4 * (g + G)) {
        // Eight little-endian i32 of each table from byte `i` (its length checked above).
        let i = 4 * g;
        let tx = _mm256_min_epi32(_mm256_add_epi32(load(t.shift_x, i), c31), c62);
        let th = _mm256_min_epi32(_mm256_add_epi32(load(t.shift_h, i), c31), c62);
        if _mm256_movemask_epi8(_mm256_or_si256(_mm256_cmpgt_epi32(one, tx), _mm256_cmpgt_epi32(one, th))) != 0 {
            break;
        }
        // SAFETY: `g + 8 ≤ n`, the length of `ax` and `ah`; loadu has no alignment requirement.
        let (vx, vh) =
            unsafe { (_mm256_loadu_si256(ax.as_ptr().add(g).cast()), _mm256_loadu_si256(ah.as_ptr().add(g).cast())) };
        let vx = _mm256_add_epi32(vx, load(t.bias, i));
        let (mx, mh) = (load(t.mult_x, i), load(t.mult_h, i));
        let odd = |v: __m256i| _mm256_srli_epi64::<32>(v);
        let (i32lo, i32hi) = (i32::MIN as i64, i32::MAX as i64);
        let path = |v, m, t| clamp4(apply4(v, m, t), i32lo, i32hi);
        let even = _mm256_add_epi64(path(vx, mx, tx), path(vh, mh, th));
        let odds = _mm256_add_epi64(path(odd(vx), odd(mx), odd(tx)), path(odd(vh), odd(mh), odd(th)));
        let (lo, hi) = (i16::MIN as i64, i16::MAX as i64);
        let (even, odds) = (clamp4(even, lo, hi), clamp4(odds, lo, hi));
        // Gates 0, 2, 4, 6 in the even lanes' low halves, 1, 3, 5, 7 moved up beside them.
        let v = _mm256_blend_epi32::<0b1010_1010>(even, _mm256_slli_epi64::<32>(odds));
        let mut lanes = [0i32; G];
        // SAFETY: `lanes` is 32 bytes; storeu has no alignment requirement.
        unsafe { _mm256_storeu_si256(lanes.as_mut_ptr().cast(), v) };
        for (o, l) in out[g..g + G].iter_mut().zip(lanes) {
            // In i16 range: clamped above.
            *o = l as i16;
        }
        g += G;
    }
    g
}
