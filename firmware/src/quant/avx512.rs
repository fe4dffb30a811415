//! The LSTM step's element-wise loops for x86 CPUs with AVX-512 (sixteen lanes, masked
//! tails), chosen at run time on x86 std builds: the input quantiser and the cell update.
//! They compute the same integers as the portable code the Cortex-M4F runs;
//! `firmware/tests/quant.rs` holds each to it.
//!
//! The cell is the portable Rust compiled a second time with the features enabled (an
//! `#[inline(always)]` body), which LLVM vectorises itself; the base x86-64 target (SSE2)
//! gives it four lanes and no masked tails. The quantiser is written with intrinsics (see
//! [`quantize`] for why).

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
