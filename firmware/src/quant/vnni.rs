//! int8 dot products with AVX-512 VNNI (`vpdpbusd`: 64 byte products summed into sixteen
//! i32 lanes in one instruction), for x86 companion computers that have it (Intel since Ice
//! Lake and Sapphire Rapids, AMD since Zen 4); chosen at run time by [`super::dot_i8_x4`],
//! [`super::dot_i8_rows`] and the convolution before the AVX2 kernels. The same integers as
//! the portable kernel for every input (`firmware/tests/quant.rs` holds each kernel to it).
//!
//! Written by hand because no crate offers an exact int8 dot product on this instruction.
//! `vpdpbusd` multiplies unsigned bytes by signed ones and, unlike `vpmaddubsw`, never
//! saturates (each product fits 16 bits, four of them sum into an i32 lane). One side goes
//! on the unsigned side with its sign bit flipped, v + 128 ∈ [0, 255], and the other stays
//! signed. For the matrix-vector products (the LSTM's gates, the dense layers) that is the
//! weight:
//!
//!   Σ x·w = Σ x·(w + 128) − 128 · Σ x,
//!
//! where Σ x is one more `vpdpbusd` (against ones) per activation chunk, shared by every
//! row. Rows go sixteen at a time (sixteen independent accumulators keep the unit busy; four
//! left it waiting on each one's latency), then four. For the convolution it is the patch,
//! shared by four weight rows, with Σ w folded into the bias ([`conv_dots_x4`]). There is no
//! exception for any weight (−128 included) and no per-row work outside the loop. A last,
//! partial chunk is a masked load (AVX-512 suppresses faults on masked lanes): the masked
//! lanes read as zero, so their products vanish whatever the other side holds.

#![allow(unsafe_code)]

use core::arch::x86_64::{
    __m512i, __mmask64, _mm256_add_epi32, _mm512_add_epi32, _mm512_castsi512_si256, _mm512_dpbusd_epi32,
    _mm512_extracti64x4_epi64, _mm512_loadu_si512, _mm512_maskz_loadu_epi8, _mm512_reduce_add_epi32, _mm512_set1_epi8,
    _mm512_set1_epi32, _mm512_setzero_si512, _mm512_shuffle_i32x4, _mm512_storeu_si512, _mm512_sub_epi32,
    _mm512_unpackhi_epi32, _mm512_unpackhi_epi64, _mm512_unpacklo_epi32, _mm512_unpacklo_epi64, _mm512_xor_si512,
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

/// Rows a block of [`dot_i8_rows`] takes at once: sixteen chains of `vpdpbusd` in flight
/// (four left the unit waiting on each one's latency), and one vector of sixteen sums.
const BLOCK_ROWS: usize = 16;

/// The sixteen accumulators of the rows of `block` (row k at `k · cols`), each
/// Σ x·(w + 128) in sixteen lanes, over `cols` bytes.
///
/// # Safety
/// `block.len() ≥ 16 · cols`, `xb.len() ≥ cols`, and the CPU has AVX-512 F, BW and VNNI.
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn dots16(xb: &[u8], block: &[u8], cols: usize) -> [__m512i; BLOCK_ROWS] {
    debug_assert!(block.len() >= BLOCK_ROWS * cols && xb.len() >= cols);
    let flip = _mm512_set1_epi8(i8::MIN);
    let mut a = [_mm512_setzero_si512(); BLOCK_ROWS];
    let mut i = 0;
    while i + LANES <= cols {
        // SAFETY: `i + 64 ≤ cols ≤ xb.len()`, and row k's chunk ends at
        // `k · cols + i + 64 ≤ 16 · cols ≤ block.len()`.
        let xv = unsafe { load(xb, i) };
        for (k, acc) in a.iter_mut().enumerate() {
            let wv = unsafe { load(block, k * cols + i) };
            *acc = _mm512_dpbusd_epi32(*acc, _mm512_xor_si512(wv, flip), xv);
        }
        i += LANES;
    }
    if i < cols {
        let m = chunk_mask(i, cols);
        // SAFETY: `i < cols`, and the mask sets lanes below `cols − i` only, so every
        // lane read lies in `x` and in row k.
        let xv = unsafe { load_masked(xb, i, m) };
        for (k, acc) in a.iter_mut().enumerate() {
            let wv = unsafe { load_masked(block, k * cols + i, m) };
            *acc = _mm512_dpbusd_epi32(*acc, _mm512_xor_si512(wv, flip), xv);
        }
    }
    a
}

/// The sixteen lane sums of sixteen vectors, as one vector in row order: pairs of rows
/// interleaved by 32-bit lanes and added, pairs of those interleaved by 64-bit lanes and
/// added, then the four 128-bit quarters gathered and added twice. Every add is a 32-bit
/// one, and integer adds wrap, so the order does not change a sum.
#[inline]
#[target_feature(enable = "avx512f")]
fn hsum16(a: [__m512i; BLOCK_ROWS]) -> __m512i {
    // Per 128-bit quarter: [r0₀+r0₂, r1₀+r1₂, r0₁+r0₃, r1₁+r1₃] for each pair of rows.
    let pair = |x: __m512i, y: __m512i| _mm512_add_epi32(_mm512_unpacklo_epi32(x, y), _mm512_unpackhi_epi32(x, y));
    let b: [__m512i; 8] = core::array::from_fn(|k| pair(a[2 * k], a[2 * k + 1]));
    // Per quarter: rows 4k..4k+4, each the sum of that quarter's four lanes.
    let quad = |x: __m512i, y: __m512i| _mm512_add_epi32(_mm512_unpacklo_epi64(x, y), _mm512_unpackhi_epi64(x, y));
    let c: [__m512i; 4] = core::array::from_fn(|k| quad(b[2 * k], b[2 * k + 1]));
    // Quarters [x₀+x₁, x₂+x₃, y₀+y₁, y₂+y₃], twice: each quarter then holds four rows' sums.
    let halves = |x: __m512i, y: __m512i| {
        _mm512_add_epi32(_mm512_shuffle_i32x4::<0b10_00_10_00>(x, y), _mm512_shuffle_i32x4::<0b11_01_11_01>(x, y))
    };
    let d = [halves(c[0], c[1]), halves(c[2], c[3])];
    halves(d[0], d[1])
}

/// [`super::dot_i8_rows`] on AVX-512 VNNI: `out.len()` rows of the row-major `w`, each
/// `x.len()` long. The caller has checked that `w` holds them all: a missing row would
/// give a wrong sum for its group (memory stays safe). The offset Σ x is taken once for
/// all rows. Blocks of sixteen rows first, then groups of four; a last group of fewer than
/// four rows repeats its last row.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
pub(super) fn dot_i8_rows(x: &[i8], w: &[u8], out: &mut [i32]) {
    let cols = x.len();
    debug_assert!(out.len() * cols <= w.len());
    let xb = bytes(x);
    let off = offset(xb, cols);
    let mut done = 0;
    while done + BLOCK_ROWS <= out.len() {
        let Some(block) = w.get(done * cols..(done + BLOCK_ROWS) * cols) else { break };
        // SAFETY: the block holds sixteen rows of `cols` bytes, `xb` is `cols` long, and the
        // CPU has the features this function is compiled for.
        let sums = _mm512_sub_epi32(hsum16(unsafe { dots16(xb, block, cols) }), _mm512_set1_epi32(off));
        let o = &mut out[done..done + BLOCK_ROWS];
        // SAFETY: `o` is sixteen i32s, 64 bytes; storeu has no alignment requirement.
        unsafe { _mm512_storeu_si512(o.as_mut_ptr().cast(), sums) };
        done += BLOCK_ROWS;
    }
    for (g, o) in out[done..].chunks_mut(4).enumerate() {
        let row = |k: usize| {
            let r = done + 4 * g + k.min(o.len() - 1);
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

/// The four rows' sums with `P` consecutive patches of `p` (each `stride` long, the patch on
/// the unsigned side): Σ (p + 128)·w per patch and row. Every chunk is a masked load, the
/// last one partial where the stride is an odd number of 32-byte halves, so the weight lanes
/// past the stride read as zero.
///
/// # Safety
/// `p.len() ≥ P · stride`, every row at least `stride` long, and the CPU has AVX-512 F, BW
/// and VNNI.
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn patch_dots<const P: usize>(p: &[u8], stride: usize, rows: [&[u8]; 4]) -> [[i32; 4]; P] {
    debug_assert!(p.len() >= P * stride && rows.iter().all(|r| r.len() >= stride));
    let flip = _mm512_set1_epi8(i8::MIN);
    let mut a = [[_mm512_setzero_si512(); 4]; P];
    let mut i = 0;
    while i < stride {
        let m = chunk_mask(i, stride);
        // SAFETY: patch q's chunk lies in `p` (`q · stride + i` plus the mask's lanes, below
        // `stride − i`), and row j's in the row, at least `stride` long.
        let xv: [__m512i; P] =
            core::array::from_fn(|q| _mm512_xor_si512(unsafe { load_masked(p, q * stride + i, m) }, flip));
        let wv: [__m512i; 4] = core::array::from_fn(|j| unsafe { load_masked(rows[j], i, m) });
        for (aq, xq) in a.iter_mut().zip(xv) {
            for (acc, wj) in aq.iter_mut().zip(wv) {
                *acc = _mm512_dpbusd_epi32(*acc, xq, wj);
            }
        }
        i += LANES;
    }
    let mut sums = [[0; 4]; P];
    for (s, aq) in sums.iter_mut().zip(a) {
        *s = hsum4(aq);
    }
    sums
}

/// [`super::conv_dots_x4`] on AVX-512 VNNI: four patches at a time against the four rows
/// (sixteen accumulators), so each weight chunk is loaded once for four patches and each
/// patch chunk once for four rows; a last one to three patches one at a time. Here the
/// patch goes on the unsigned side, p + 128 (one `vpxord` a chunk, shared by the rows), and
/// the weight stays signed:
///
///   Σ p·w = Σ (p + 128)·w − 128 · Σ w,
///
/// where Σ w runs over the row's `stride` bytes as they are read (a row read in place runs
/// into the next one: the patch's zero tail no longer cancels those bytes, the correction
/// does), once a call. Exact for every weight, −128 included. `false` (nothing written) for
/// a stride that is not whole 32-byte chunks, rows shorter than it or `out` too short for
/// the `patches.len() / stride` patches: the caller then takes another kernel.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
pub(super) fn conv_dots_x4(patches: &[i8], stride: usize, rows: [&[u8]; 4], out: &mut [i32], bias: [i32; 4]) -> bool {
    let n = patches.len().checked_div(stride).unwrap_or(0);
    let to = out.len() / 4;
    if stride == 0 || !stride.is_multiple_of(32) || rows.iter().any(|r| r.len() < stride) || n > to {
        return false;
    }
    let rows = rows.map(|r| &r[..stride]);
    let pb = bytes(patches);
    let ones = _mm512_set1_epi8(1);
    // The correction 128 · Σ w of each row, folded into its bias.
    let b: [i32; 4] = core::array::from_fn(|j| {
        let mut s = _mm512_setzero_si512();
        let mut i = 0;
        while i < stride {
            // SAFETY: `i < stride = len`, and the mask sets lanes below `stride − i` only.
            s = _mm512_dpbusd_epi32(s, ones, unsafe { load_masked(rows[j], i, chunk_mask(i, stride)) });
            i += LANES;
        }
        bias[j].wrapping_sub(_mm512_reduce_add_epi32(s).wrapping_mul(128))
    });
    let mut put = |xx: usize, d: [i32; 4]| {
        for (j, d) in d.into_iter().enumerate() {
            out[j * to + xx] = d.wrapping_add(b[j]);
        }
    };
    let mut xx = 0;
    while xx + 4 <= n {
        // SAFETY: four patches of `stride` bytes (`xx + 4 ≤ n`), rows `stride` long.
        let d = unsafe { patch_dots::<4>(&pb[xx * stride..(xx + 4) * stride], stride, rows) };
        for (q, d) in d.into_iter().enumerate() {
            put(xx + q, d);
        }
        xx += 4;
    }
    for xx in xx..n {
        // SAFETY: one patch of `stride` bytes (`xx < n`), rows `stride` long.
        let [d] = unsafe { patch_dots::<1>(&pb[xx * stride..(xx + 1) * stride], stride, rows) };
        put(xx, d);
    }
    true
}
