//! The LSTM step's element-wise loops for x86 CPUs with AVX-512 (sixteen lanes, masked
//! tails), chosen at run time on x86 std builds: the input quantiser, the gates'
//! requantisation and the cell update. They compute the same integers as the portable code
//! the Cortex-M4F runs; `firmware/tests/quant.rs` holds each to it.
//!
//! The cell is the portable Rust compiled a second time with the features enabled (an
//! `#[inline(always)]` body), which LLVM vectorises itself; the base x86-64 target (SSE2)
//! gives it four lanes and no masked tails. The quantiser and the requantisation are
//! written with intrinsics (see [`quantize`] and [`gate_preactivations`] for why).

#![allow(unsafe_code)]

use super::QParams;

/// The CPU features these copies are compiled for.
#[inline]
pub(super) fn available() -> bool {
    std::is_x86_feature_detected!("avx512f")
        && std::is_x86_feature_detected!("avx512bw")
        && std::is_x86_feature_detected!("avx512vl")
}

/// [`QParams::quantize`] of sixteen values at a time.
///
/// The one loop here written with intrinsics: LLVM turns the saturating `as i32` of the
/// portable code into sixteen scalar conversions. Each step of the definition is spelt out
/// instead, for any zero point (the tests hold it to the portable code on every bit pattern):
/// the quotient, the rounding half away from zero, the saturating conversion (≥ 2³¹ gives
/// `i32::MAX`, NaN gives 0, where `vcvttps2dq` gives `i32::MIN` for both), the saturating
/// add of the zero point, the zero point alone for a non-finite input, and the clamp to int8
/// (`vpmovsdb` narrows with it).
///
/// # Safety
/// The CPU must support AVX-512 F, BW and VL ([`available`]).
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
pub(super) unsafe fn quantize(q: QParams, x: &[f32], out: &mut [i8]) {
    use core::arch::x86_64::*;
    let n = x.len().min(out.len());
    let scale = _mm512_set1_ps(q.scale);
    let sign = _mm512_set1_epi32(i32::MIN);
    let half = _mm512_set1_ps(0.5);
    let two31 = _mm512_set1_ps(2_147_483_648.0);
    let exponent = _mm512_set1_epi32(0x7f80_0000);
    let zp = _mm512_set1_epi32(q.zero_point);
    // The saturating add of a scalar: clamp first so that the wrapping add cannot overflow.
    let (lo, hi) =
        if q.zero_point >= 0 { (i32::MIN, i32::MAX - q.zero_point) } else { (i32::MIN - q.zero_point, i32::MAX) };
    let (lo, hi) = (_mm512_set1_epi32(lo), _mm512_set1_epi32(hi));
    let mut i = 0;
    while i < n {
        let m: __mmask16 = if n - i >= 16 { !0 } else { (1u16 << (n - i)) - 1 };
        // SAFETY: the masked lanes are neither read nor written (AVX-512 suppresses their
        // faults); the others lie within `x` and `out` (i + lane < n).
        let xv = unsafe { _mm512_maskz_loadu_ps(m, x.as_ptr().add(i)) };
        let v = _mm512_div_ps(xv, scale);
        // 0.5 with the quotient's sign, then the sum (as `v + 0.5f32.copysign(v)`).
        let h = _mm512_castsi512_ps(_mm512_or_si512(
            _mm512_and_si512(_mm512_castps_si512(v), sign),
            _mm512_castps_si512(half),
        ));
        let r = _mm512_add_ps(v, h);
        let t = _mm512_cvttps_epi32(r);
        let t = _mm512_mask_mov_epi32(t, _mm512_cmp_ps_mask::<_CMP_GE_OQ>(r, two31), _mm512_set1_epi32(i32::MAX));
        let t = _mm512_mask_mov_epi32(t, _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(r, r), _mm512_setzero_si512());
        let t = _mm512_add_epi32(_mm512_min_epi32(_mm512_max_epi32(t, lo), hi), zp);
        let finite = _mm512_cmpneq_epi32_mask(_mm512_and_si512(_mm512_castps_si512(xv), exponent), exponent);
        let t = _mm512_mask_mov_epi32(zp, finite, t);
        // SAFETY: as the load.
        unsafe { _mm512_mask_cvtsepi32_storeu_epi8(out.as_mut_ptr().add(i).cast(), m, t) };
        i += 16;
    }
}

/// [`super::lstm_cell_portable`] compiled for AVX-512.
///
/// # Safety
/// As [`quantize`].
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
pub(super) unsafe fn lstm_cell(gates: &[i16], c: &mut [i16], h: &mut [i8]) {
    super::lstm_cell_portable(gates, c, h)
}

/// [`super::gate_preactivations`] sixteen gates at a time: the AVX2 kernel's algorithm
/// (`avx2::gate_preactivations`, eight at a time) on 512-bit vectors, where AVX-512 has the
/// 64-bit arithmetic shift and min/max that AVX2 builds from compares and blends. The two
/// paths' products go in 64-bit lanes (even gates, then odd), rounded half away from zero
/// and clamped as [`super::Multiplier::apply`] does, then summed and saturated to i16.
/// Returns how many gates it wrote, from the first: it stops before a group whose tables
/// run short or whose shifts need `apply`'s left-shift path (31 + shift ≤ 0), and the
/// caller does the rest.
///
/// # Safety
/// As [`quantize`].
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
pub(super) unsafe fn gate_preactivations(ax: &[i32], ah: &[i32], t: super::GateTables<'_>, out: &mut [i16]) -> usize {
    use core::arch::x86_64::{
        __m512i, _mm256_storeu_si256, _mm512_add_epi32, _mm512_add_epi64, _mm512_and_si512, _mm512_cmplt_epi32_mask,
        _mm512_cvtepi32_epi16, _mm512_loadu_si512, _mm512_mask_blend_epi32, _mm512_max_epi64, _mm512_min_epi32,
        _mm512_min_epi64, _mm512_mul_epi32, _mm512_set1_epi32, _mm512_set1_epi64, _mm512_slli_epi64, _mm512_sllv_epi64,
        _mm512_srai_epi64, _mm512_srli_epi64, _mm512_srlv_epi64, _mm512_sub_epi64, _mm512_xor_si512,
    };
    const G: usize = 16;
    let n = out.len().min(ax.len()).min(ah.len());
    let tables = [t.bias, t.mult_x, t.shift_x, t.mult_h, t.shift_h];
    let (c31, c62, one) = (_mm512_set1_epi32(31), _mm512_set1_epi32(62), _mm512_set1_epi32(1));
    // x · m >> t in 64-bit lanes, rounded half away from zero on the magnitude (|x · m| ≤
    // 2⁶², t in 1..=62 in each lane's low half), clamped to i32.
    let apply = |x: __m512i, m: __m512i, t: __m512i| {
        let t = _mm512_and_si512(t, _mm512_set1_epi64(0xFFFF_FFFF));
        let prod = _mm512_mul_epi32(x, m);
        let sign = _mm512_srai_epi64::<63>(prod);
        let mag = _mm512_sub_epi64(_mm512_xor_si512(prod, sign), sign);
        let half = _mm512_sllv_epi64(_mm512_set1_epi64(1), _mm512_sub_epi64(t, _mm512_set1_epi64(1)));
        let r = _mm512_srlv_epi64(_mm512_add_epi64(mag, half), t);
        let r = _mm512_sub_epi64(_mm512_xor_si512(r, sign), sign);
        _mm512_min_epi64(_mm512_max_epi64(r, _mm512_set1_epi64(i32::MIN as i64)), _mm512_set1_epi64(i32::MAX as i64))
    };
    let odd = |v: __m512i| _mm512_srli_epi64::<32>(v);
    let to_i16 = |v: __m512i| {
        _mm512_min_epi64(_mm512_max_epi64(v, _mm512_set1_epi64(i16::MIN as i64)), _mm512_set1_epi64(i16::MAX as i64))
    };
    let mut g = 0;
    while g + G <= n && tables.iter().all(|t| t.len() >= 4 * (g + G)) {
        // Sixteen little-endian i32 of a table from byte `4g` (its length checked above).
        // SAFETY: `4g + 64 ≤ len`; loadu has no alignment requirement.
        let ld = |s: &[u8]| unsafe { _mm512_loadu_si512(s.as_ptr().add(4 * g).cast()) };
        let tx = _mm512_min_epi32(_mm512_add_epi32(ld(t.shift_x), c31), c62);
        let th = _mm512_min_epi32(_mm512_add_epi32(ld(t.shift_h), c31), c62);
        if _mm512_cmplt_epi32_mask(tx, one) | _mm512_cmplt_epi32_mask(th, one) != 0 {
            break;
        }
        // SAFETY: `g + 16 ≤ n`, the length of `ax` and `ah`.
        let (vx, vh) =
            unsafe { (_mm512_loadu_si512(ax.as_ptr().add(g).cast()), _mm512_loadu_si512(ah.as_ptr().add(g).cast())) };
        let vx = _mm512_add_epi32(vx, ld(t.bias));
        let (mx, mh) = (ld(t.mult_x), ld(t.mult_h));
        let even = to_i16(_mm512_add_epi64(apply(vx, mx, tx), apply(vh, mh, th)));
        let odds = to_i16(_mm512_add_epi64(apply(odd(vx), odd(mx), odd(tx)), apply(odd(vh), odd(mh), odd(th))));
        // Even gates in the even lanes' low halves, odd ones moved up beside them; each in
        // i16 range, so the narrowing truncation keeps it.
        let v = _mm512_mask_blend_epi32(0xAAAA, even, _mm512_slli_epi64::<32>(odds));
        // SAFETY: `g + 16 ≤ n ≤ out.len()`: sixteen i16, 32 bytes.
        unsafe { _mm256_storeu_si256(out.as_mut_ptr().add(g).cast(), _mm512_cvtepi32_epi16(v)) };
        g += G;
    }
    g
}
