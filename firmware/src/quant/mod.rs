//! Integer kernels: int8 tensors with per-tensor activation scales and zero points, int8
//! weights with per-output-channel scales, int32 accumulators, fixed-point requantisation
//! (a Q31 multiplier and a right shift, rounding half away from zero as gemmlowp/TFLite do),
//! and int16 lookup-table sigmoid and tanh for the LSTM gates.
//!
//! Fixed-point formats used by the LSTM cell:
//! * gate pre-activations: int16 Q3.12 (range ±8, where the tables saturate);
//! * gate outputs: int16 Q0.15 (sigmoid in [0, 1), tanh in (-1, 1));
//! * cell state: int16 Q4.11 (range ±16);
//! * hidden state: int8 with scale 1/128 and zero point 0.
//!
//! No allocation, no panics: every index is checked by construction (slices are sized by
//! the caller and asserted once by the policy loader).

#[cfg(all(feature = "std", target_arch = "x86_64"))]
mod avx2;
#[cfg(all(feature = "std", target_arch = "x86_64"))]
mod avx512;
pub mod lut;
#[cfg(all(feature = "std", target_arch = "x86_64"))]
mod vnni;

/// Q-format of gate pre-activations (fraction bits).
pub const GATE_FRAC: u32 = 12;
/// Q-format of the cell state (fraction bits).
pub const CELL_FRAC: u32 = 11;
/// Scale of the int8 hidden state.
pub const HIDDEN_SCALE: f32 = 1.0 / 128.0;

/// A real multiplier as Q31 mantissa and right shift: `real ≈ mult · 2^-31 · 2^-shift`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Multiplier {
    /// Mantissa in [2^30, 2^31).
    pub mult: i32,
    /// Right shift (may be negative for a left shift).
    pub shift: i32,
}

impl Multiplier {
    /// Represent `real` (> 0, finite) as a fixed-point multiplier; `None` if out of range.
    pub fn from_real(real: f64) -> Option<Self> {
        if !(real.is_finite() && real > 0.0) {
            return None;
        }
        let mut m = real;
        let mut shift = 0i32;
        while m < 0.5 {
            m *= 2.0;
            shift += 1;
        }
        while m >= 1.0 {
            m /= 2.0;
            shift -= 1;
        }
        let mut q = (m * (1i64 << 31) as f64 + 0.5) as i64;
        if q == 1i64 << 31 {
            q /= 2;
            shift -= 1;
        }
        if !(-31..=62).contains(&shift) {
            return None;
        }
        Some(Multiplier { mult: q as i32, shift })
    }

    /// The real value this multiplier stands for.
    pub fn to_real(self) -> f64 {
        let mut r = self.mult as f64 / (1u64 << 31) as f64;
        for _ in 0..self.shift.unsigned_abs() {
            r = if self.shift > 0 { r / 2.0 } else { r * 2.0 };
        }
        r
    }

    /// `round(x · real)`, saturating to i32.
    pub fn apply(self, x: i32) -> i32 {
        let prod = x as i64 * self.mult as i64;
        // In i64: no shift overflows it (the blob's are within −31..=62).
        let total = 31 + self.shift as i64;
        if total <= 0 {
            return prod.saturating_mul(1i64 << (-total).min(62)).clamp(i32::MIN as i64, i32::MAX as i64) as i32;
        }
        let total = total.min(62) as u32;
        let half = 1i64 << (total - 1);
        // Round half away from zero: on the magnitude, then the sign back, without a branch
        // (the sign of a convolution's accumulator is not predictable). |prod| ≤ 2^62.
        let sign = prod >> 63;
        let r = ((((prod ^ sign) - sign) + half) >> total ^ sign) - sign;
        r.clamp(i32::MIN as i64, i32::MAX as i64) as i32
    }
}

/// Quantisation of an int8 activation tensor: `real = scale · (q - zero_point)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QParams {
    /// Scale.
    pub scale: f32,
    /// Zero point in [-128, 127].
    pub zero_point: i32,
}

impl QParams {
    /// Quantise one value.
    #[inline]
    pub fn quantize(self, x: f32) -> i8 {
        // Without branches, so that a loop of them vectorises (the policy's input layer):
        // `round_i32` of the quotient (`as i32` saturates, and −0.0 rounds to 0 either way).
        let v = x / self.scale;
        let q = ((v + 0.5f32.copysign(v)) as i32).saturating_add(self.zero_point);
        let q = if x.is_finite() { q } else { self.zero_point };
        q.clamp(-128, 127) as i8
    }

    /// Quantise `x` into `out`, element by element (up to the shorter of the two), as
    /// [`QParams::quantize`] does; on x86 std builds with AVX-512 the same loop runs compiled
    /// for it (the same integers).
    pub fn quantize_into(self, x: &[f32], out: &mut [i8]) {
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if avx512::available() {
            // SAFETY: the CPU supports AVX-512 F, BW and VL (checked just above).
            #[allow(unsafe_code)]
            unsafe {
                avx512::quantize(self, x, out)
            };
            return;
        }
        quantize_portable(self, x, out)
    }

    /// Dequantise one value.
    pub fn dequantize(self, q: i8) -> f32 {
        self.scale * (q as i32 - self.zero_point) as f32
    }

    /// Parameters covering `[min, max]` (widened to include 0).
    pub fn from_range(min: f32, max: f32) -> Self {
        let (lo, hi) = (min.min(0.0), max.max(0.0));
        let scale = if hi > lo { (hi - lo) / 255.0 } else { 1.0 };
        let zp = round_i32(-128.0 - lo / scale);
        QParams { scale, zero_point: zp.clamp(-128, 127) }
    }
}

/// [`QParams::quantize_into`] in plain Rust, every target; public so that tests hold the
/// vectorised copy to it.
#[inline(always)]
pub fn quantize_portable(q: QParams, x: &[f32], out: &mut [i8]) {
    for (d, &v) in out.iter_mut().zip(x) {
        *d = q.quantize(v);
    }
}

/// Round half away from zero, saturating (core has no `f32::round` without std).
pub fn round_i32(x: f32) -> i32 {
    if x >= 0.0 { (x + 0.5) as i32 } else { (x - 0.5) as i32 }
}

/// Dot product of an int8 activation vector with an int8 weight row (`w` holds the
/// weight bytes, two's complement). The activations' zero point is not subtracted here: the
/// quantiser folds `-zero_point · Σ w` into each row's bias. |x·w| ≤ 2^14, so rows up to
/// 2^17 long cannot overflow i32.
#[inline]
pub fn dot_i8(x: &[i8], w: &[u8]) -> i32 {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2 (checked just above).
        #[allow(unsafe_code)]
        return unsafe { dot_i8_avx2(x, w) };
    }
    dot_i8_portable(x, w)
}

/// [`dot_i8`] compiled for AVX2 (companion computers with x86 CPUs); same results.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
fn dot_i8_avx2(x: &[i8], w: &[u8]) -> i32 {
    dot_i8_portable(x, w)
}

/// Four [`dot_i8`]s of one activation vector with four weight rows (a matrix-vector
/// product's rows four at a time: the activations are read once for the four), on the
/// fastest [`DotKernel`] this CPU has.
#[inline]
pub fn dot_i8_x4(x: &[i8], rows: [&[u8]; 4]) -> [i32; 4] {
    // The SIMD kernels decline rows of different lengths (a matrix's last group may hold
    // empty rows); the portable one takes everything.
    DotKernel::ALL
        .into_iter()
        .find_map(|k| dot_i8_x4_on(k, x, rows))
        .unwrap_or_else(|| rows.map(|r| dot_i8_portable(x, r)))
}

/// A row-major int8 weight matrix (two's-complement bytes, rows `cols` long) with what the
/// SIMD kernels need to know of it: whether any weight is −128, found once when the matrix is
/// made (the policy loader makes one per layer). The AVX2 kernel is exact without a check in
/// its inner loop only where no weight is −128, which is what the quantiser writes.
#[derive(Debug, Clone, Copy)]
pub struct WeightRows<'a> {
    bytes: &'a [u8],
    cols: usize,
    holds_min: bool,
}

impl<'a> WeightRows<'a> {
    /// The matrix in `bytes` with rows `cols` long (a last partial row is never read as a
    /// row); scans the bytes once for −128.
    pub fn new(bytes: &'a [u8], cols: usize) -> Self {
        WeightRows { bytes, cols, holds_min: bytes.contains(&0x80) }
    }

    /// The matrix whose −128 scan the blob parser has done (`holds_min` is what it found).
    pub(crate) fn scanned(bytes: &'a [u8], cols: usize, holds_min: bool) -> Self {
        WeightRows { bytes, cols, holds_min }
    }

    /// The weight bytes.
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }

    /// Whole rows held.
    pub fn rows(&self) -> usize {
        self.bytes.len().checked_div(self.cols).unwrap_or(0)
    }

    /// Whether some weight is −128.
    pub fn holds_min(&self) -> bool {
        self.holds_min
    }

    /// Row `r` (empty past the end).
    pub fn row(&self, r: usize) -> &'a [u8] {
        r.checked_mul(self.cols).and_then(|a| self.bytes.get(a..a.checked_add(self.cols)?)).unwrap_or(&[])
    }

    /// The rows from `first` on (none past the end); the −128 flag stays the whole matrix's.
    pub fn from_row(&self, first: usize) -> Self {
        let bytes = first.checked_mul(self.cols).and_then(|a| self.bytes.get(a..)).unwrap_or(&[]);
        WeightRows { bytes, ..*self }
    }
}

/// The dot products of `x` with rows `0..out.len()` of `w` into `out` (a matrix-vector
/// product; a row that `w` does not hold, or an `x` shorter than a row, is taken as
/// [`dot_i8_x4`] takes them), on the fastest [`DotKernel`] this CPU has. Same integers on
/// every kernel.
pub fn dot_i8_rows(x: &[i8], w: WeightRows<'_>, out: &mut [i32]) {
    if [DotKernel::Avx512Vnni, DotKernel::Avx2].into_iter().any(|k| dot_i8_rows_on(k, x, w, out)) {
        return;
    }
    // Four rows at a time on the fastest kernel that takes them (AVX2's checks −128).
    for (g, o) in out.chunks_mut(4).enumerate() {
        let d = dot_i8_x4(x, [w.row(4 * g), w.row(4 * g + 1), w.row(4 * g + 2), w.row(4 * g + 3)]);
        o.copy_from_slice(&d[..o.len()]);
    }
}

/// [`dot_i8_rows`] on the named kernel; `false` (nothing written) where this build or CPU
/// cannot run it, or where a SIMD kernel does not take the shapes: an `x` shorter than a
/// row, a `w` that does not hold every row, and for AVX2 also rows shorter than 32 bytes or
/// a matrix holding −128. [`DotKernel::Portable`] takes everything.
pub fn dot_i8_rows_on(kernel: DotKernel, x: &[i8], w: WeightRows<'_>, out: &mut [i32]) -> bool {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    let (cols, whole) = (w.cols, x.len() >= w.cols && out.len() <= w.rows());
    match kernel {
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        DotKernel::Avx512Vnni if whole && kernel.is_available() => {
            // SAFETY: the CPU supports AVX-512 F, BW and VNNI (checked just above).
            #[allow(unsafe_code)]
            unsafe {
                vnni::dot_i8_rows(&x[..cols], w.bytes, out)
            };
            true
        }
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        DotKernel::Avx2 if whole && !w.holds_min && cols >= avx2::LANES && kernel.is_available() => {
            // SAFETY: the CPU supports AVX2 (checked just above).
            #[allow(unsafe_code)]
            unsafe {
                avx2::dot_i8_rows_min_free(&x[..cols], w.bytes, out)
            };
            true
        }
        DotKernel::Portable => {
            for (r, y) in out.iter_mut().enumerate() {
                *y = dot_i8_portable(x, w.row(r));
            }
            true
        }
        _ => false,
    }
}

/// The kernels [`dot_i8_x4`] chooses among at run time, fastest first. All give the same
/// integers; tests and benchmarks name one with [`dot_i8_x4_on`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DotKernel {
    /// AVX-512 VNNI (`vpdpbusd`), x86 std builds on CPUs that have it.
    Avx512Vnni,
    /// AVX2 (`vpmaddubsw`), x86 std builds.
    Avx2,
    /// Plain Rust, every target (the Cortex-M4F build runs only this).
    Portable,
}

impl DotKernel {
    /// Every kernel, fastest first.
    pub const ALL: [DotKernel; 3] = [DotKernel::Avx512Vnni, DotKernel::Avx2, DotKernel::Portable];

    /// Whether this build on this CPU can run the kernel (detected at run time; without
    /// `std` only [`DotKernel::Portable`]).
    #[inline]
    pub fn is_available(self) -> bool {
        match self {
            DotKernel::Portable => true,
            #[cfg(all(feature = "std", target_arch = "x86_64"))]
            DotKernel::Avx2 => std::is_x86_feature_detected!("avx2"),
            #[cfg(all(feature = "std", target_arch = "x86_64"))]
            DotKernel::Avx512Vnni => {
                std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("avx512bw")
                    && std::is_x86_feature_detected!("avx512vnni")
            }
            #[cfg(not(all(feature = "std", target_arch = "x86_64")))]
            _ => false,
        }
    }
}

/// [`dot_i8_x4`] on the named kernel; `None` where this build or CPU cannot run it, or where
/// a SIMD kernel is named for rows of different lengths (which it does not take).
pub fn dot_i8_x4_on(kernel: DotKernel, x: &[i8], rows: [&[u8]; 4]) -> Option<[i32; 4]> {
    if !kernel.is_available() {
        return None;
    }
    match kernel {
        DotKernel::Portable => Some(rows.map(|r| dot_i8_portable(x, r))),
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        // SAFETY: the CPU supports the kernel's instructions (checked above).
        #[allow(unsafe_code)]
        DotKernel::Avx512Vnni => {
            rows.iter().all(|r| r.len() == rows[0].len()).then(|| unsafe { vnni::dot_i8_x4(x, rows) })
        }
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        // SAFETY: as above.
        #[allow(unsafe_code)]
        DotKernel::Avx2 => rows.iter().all(|r| r.len() == rows[0].len()).then(|| unsafe { avx2::dot_i8_x4(x, rows) }),
        #[cfg(not(all(feature = "std", target_arch = "x86_64")))]
        _ => None,
    }
}

/// The portable [`dot_i8`]: every target without AVX2 (the Cortex-M4F build among them)
/// runs it; public so that tests hold the AVX2 kernels to it.
#[inline(always)]
pub fn dot_i8_portable(x: &[i8], w: &[u8]) -> i32 {
    const LANES: usize = 32;
    let n = x.len().min(w.len());
    let split = n - n % LANES;
    // Independent lane accumulators let the compiler use packed multiply-add (pmaddwd on
    // x86 SSE2, smlal on Arm).
    let mut acc = [0i32; LANES];
    for (a, b) in x[..split].chunks_exact(LANES).zip(w[..split].chunks_exact(LANES)) {
        for k in 0..LANES {
            acc[k] = acc[k].wrapping_add(a[k] as i16 as i32 * (b[k] as i8 as i16 as i32));
        }
    }
    // Wrapping, as the SIMD kernels' lanes do: rows of 2^17 bytes or more give the same
    // sum modulo 2^32 on every kernel, in debug builds as in release.
    let mut total = acc.iter().fold(0i32, |t, &a| t.wrapping_add(a));
    for (&a, &b) in x[split..n].iter().zip(&w[split..n]) {
        total = total.wrapping_add(a as i32 * (b as i8 as i32));
    }
    total
}

/// A dense layer's output stage: requantise `acc` with `m` to the output zero point, clamp
/// to int8 (and to the zero point from below if `relu`).
#[inline]
pub fn requantize_i8(acc: i32, m: Multiplier, out_zp: i32, relu: bool) -> i8 {
    let lo = if relu { out_zp.max(-128) } else { -128 };
    m.apply(acc).saturating_add(out_zp).clamp(lo, 127) as i8
}

/// An LSTM gate's pre-activation in Q3.12: the input path's accumulator plus its bias
/// through `mx`, the recurrent path's through `mh`, summed and saturated to i16.
#[inline]
pub fn gate_preactivation(ax: i32, bias: i32, mx: Multiplier, ah: i32, mh: Multiplier) -> i16 {
    let v = mx.apply(ax.wrapping_add(bias)) as i64 + mh.apply(ah) as i64;
    v.clamp(i16::MIN as i64, i16::MAX as i64) as i16
}

/// A block of LSTM gates' tables as the blob stores them: little-endian i32 arrays, one
/// value a gate, the block's first gate first.
#[derive(Debug, Clone, Copy)]
pub struct GateTables<'a> {
    /// Biases in input-path accumulator units.
    pub bias: &'a [u8],
    /// Input-path Q31 mantissas.
    pub mult_x: &'a [u8],
    /// Input-path shifts.
    pub shift_x: &'a [u8],
    /// Recurrent-path Q31 mantissas.
    pub mult_h: &'a [u8],
    /// Recurrent-path shifts.
    pub shift_h: &'a [u8],
}

impl<'a> GateTables<'a> {
    /// The tables from gate `g` on (empty past a table's end).
    #[cfg_attr(not(all(feature = "std", target_arch = "x86_64")), allow(dead_code))]
    fn skip_gates(&self, g: usize) -> GateTables<'a> {
        let skip = |t: &'a [u8]| t.get(4 * g..).unwrap_or(&[]);
        GateTables {
            bias: skip(self.bias),
            mult_x: skip(self.mult_x),
            shift_x: skip(self.shift_x),
            mult_h: skip(self.mult_h),
            shift_h: skip(self.shift_h),
        }
    }

    /// Gate `g`'s bias and two multipliers (zeros past a table's end).
    fn at(&self, g: usize) -> (i32, Multiplier, Multiplier) {
        let v = |t: &[u8]| t.get(4 * g..4 * g + 4).map_or(0, |b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]));
        let mx = Multiplier { mult: v(self.mult_x), shift: v(self.shift_x) };
        (v(self.bias), mx, Multiplier { mult: v(self.mult_h), shift: v(self.shift_h) })
    }
}

/// [`gate_preactivation`] for gates `0..out.len()` of a block, from their two accumulators
/// (`ax`, `ah`, at least `out.len()` each, else the rest of `out` is left as it was) and
/// their tables; eight gates at a time on AVX2 where this build and CPU have it. Same
/// integers either way.
pub fn gate_preactivations(ax: &[i32], ah: &[i32], t: GateTables<'_>, out: &mut [i16]) {
    let n = out.len().min(ax.len()).min(ah.len());
    #[allow(unused_mut)]
    let mut done = 0;
    // Sixteen gates at a time where the CPU has AVX-512, then eight with AVX2; each stops
    // where its tables or shifts stop it, and the next takes over from there.
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    {
        if avx512::available() {
            // SAFETY: the CPU supports AVX-512 F, BW and VL (checked just above).
            #[allow(unsafe_code)]
            {
                done = unsafe { avx512::gate_preactivations(&ax[..n], &ah[..n], t, &mut out[..n]) };
            }
        }
        if DotKernel::Avx2.is_available() {
            // SAFETY: the CPU supports AVX2 (checked just above).
            #[allow(unsafe_code)]
            {
                done += unsafe {
                    avx2::gate_preactivations(&ax[done..n], &ah[done..n], t.skip_gates(done), &mut out[done..n])
                };
            }
        }
    }
    for g in done..n {
        let (bias, mx, mh) = t.at(g);
        out[g] = gate_preactivation(ax[g], bias, mx, ah[g], mh);
    }
}

/// Sigmoid of a Q3.12 value, in Q0.15, by linear interpolation in [`lut::SIGMOID_Q15`].
#[inline]
pub fn sigmoid_q15(x: i16) -> i16 {
    interpolate(&lut::SIGMOID_Q15, x)
}

/// Tanh of a Q3.12 value, in Q0.15, by linear interpolation in [`lut::TANH_Q15`].
#[inline]
pub fn tanh_q15(x: i16) -> i16 {
    interpolate(&lut::TANH_Q15, x)
}

fn interpolate(t: &[i16; 257], x: i16) -> i16 {
    // x in Q3.12 covers [-8, 8): table step 1/16 = 256 units of Q3.12.
    let u = x as i32 + 8 * 4096; // [0, 65535]
    let i = (u >> 8) as usize; // 0..=255
    let f = u & 0xFF;
    let (a, b) = (t[i] as i32, t[(i + 1).min(256)] as i32);
    (a + (((b - a) * f + 128) >> 8)) as i16
}

/// One LSTM cell update in fixed point. `gates` holds the four Q3.12 pre-activations per
/// unit in ONNX order (input, output, forget, cell); `c` is the Q4.11 cell state (updated in
/// place); the new hidden state goes to `h` as int8 with scale 1/128.
/// On x86 std builds with AVX-512 the same loop runs compiled for it (the same integers).
pub fn lstm_cell(gates: &[i16], c: &mut [i16], h: &mut [i8]) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if avx512::available() {
        // SAFETY: the CPU supports AVX-512 F, BW and VL (checked just above).
        #[allow(unsafe_code)]
        unsafe {
            avx512::lstm_cell(gates, c, h)
        };
        return;
    }
    lstm_cell_portable(gates, c, h)
}

/// [`lstm_cell`] in plain Rust, every target; public so that tests hold the vectorised copy
/// to it.
#[inline(always)]
pub fn lstm_cell_portable(gates: &[i16], c: &mut [i16], h: &mut [i8]) {
    let n = c.len().min(h.len()).min(gates.len() / 4);
    for u in 0..n {
        let i = sigmoid_q15(gates[u]) as i32;
        let o = sigmoid_q15(gates[n + u]) as i32;
        let f = sigmoid_q15(gates[2 * n + u]) as i32;
        let g = tanh_q15(gates[3 * n + u]) as i32;
        // f·c: Q0.15 · Q4.11 → Q4.26 → Q4.11; i·g: Q0.30 → Q4.11.
        let fc = (f * c[u] as i32 + (1 << 14)) >> 15;
        let ig = (i * g + (1 << 18)) >> 19;
        let cn = (fc + ig).clamp(i16::MIN as i32, i16::MAX as i32);
        c[u] = cn as i16;
        // tanh(c): Q4.11 → Q3.12 (saturating).
        let tc = tanh_q15((cn * 2).clamp(i16::MIN as i32, i16::MAX as i32) as i16) as i32;
        // o·tanh(c): Q0.30 → int8 of scale 1/128: shift by 23.
        let hv = (o * tc + (1 << 22)) >> 23;
        h[u] = hv.clamp(-128, 127) as i8;
    }
}

/// Geometry of one encoder convolution: stride 1, `same` zero padding (`kernel / 2` on each
/// side), ReLU, then a 2 × 2 max-pool with stride 2 (odd sizes round down). Tensors are
/// channel-major `[channels][height][width]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvShape {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Square kernel side (odd).
    pub kernel: usize,
    /// Input height.
    pub height: usize,
    /// Input width.
    pub width: usize,
}

impl ConvShape {
    /// Height after pooling.
    pub fn out_height(&self) -> usize {
        self.height / 2
    }
    /// Width after pooling.
    pub fn out_width(&self) -> usize {
        self.width / 2
    }
    /// Input values.
    pub fn input_len(&self) -> usize {
        self.in_channels * self.height * self.width
    }
    /// Output values after pooling.
    pub fn output_len(&self) -> usize {
        self.out_channels * self.out_height() * self.out_width()
    }
    /// Weight values `[out][in][k][k]`.
    pub fn weight_len(&self) -> usize {
        self.out_channels * self.in_channels * self.kernel * self.kernel
    }
}

/// A buffer handed to [`conv_relu_pool`] is shorter than its shape needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BufferTooSmall;

impl core::fmt::Display for BufferTooSmall {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str("a convolution buffer is shorter than its shape needs")
    }
}

impl core::error::Error for BufferTooSmall {}

/// Most terms (`in_channels · k · k`) per convolution output: |q·w| ≤ 2^14 and the
/// folded zero point at most as much again, so the accumulator stays inside i32.
pub const MAX_CONV_TERMS: usize = 32_768;

/// Output channels of a convolution whose folded biases [`conv_relu_pool`] keeps on its
/// stack.
const BIAS_CACHE: usize = 256;

/// Length of one padded patch (and weight row) of `terms` values in [`conv_relu_pool`]:
/// rounded up to the dot product's 32 lanes.
pub const fn conv_patch_stride(terms: usize) -> usize {
    terms.div_ceil(32) * 32
}

/// One int8 convolution with ReLU and 2 × 2 max-pool. `x` is the int8 input at zero point
/// `in_zp`, `w` the int8 weights `[out][in][k][k]` as bytes, `bias(o)` the bias in
/// accumulator units, `mult(o)` the requantisation to the output scale. Scratch: `patches`
/// holds one output row's input patches (`width · conv_patch_stride(in·k·k)` values;
/// padding is the zero point, so folding `−in_zp·Σw` into the bias is exact), `wrow` at
/// least one weight row padded the same way (the last rows, copied so that no read runs
/// past `w`), `acc` two rows of accumulators for every output channel
/// (`2 · out · width`). Each output is a dot
/// product of a patch with a weight row, as a dense layer's, four output channels at a time
/// ([`dot_i8_x4`]: each patch is read once for four weight rows). Pooling takes the maximum
/// accumulator: requantisation is monotonic, so this equals pooling after it. Writes
/// `[out][h/2][w/2]` int8 at zero point `out_zp`.
#[allow(clippy::too_many_arguments)]
pub fn conv_relu_pool(
    s: ConvShape,
    x: &[i8],
    in_zp: i32,
    w: &[u8],
    bias: impl Fn(usize) -> i32,
    mult: impl Fn(usize) -> Multiplier,
    out_zp: i32,
    patches: &mut [i8],
    wrow: &mut [u8],
    acc: &mut [i32],
    y: &mut [i8],
) -> Result<(), BufferTooSmall> {
    let (wd, k, c_in, c_out) = (s.width, s.kernel, s.in_channels, s.out_channels);
    let terms = c_in * k * k;
    // Patches padded with zeros to whole SIMD chunks: the dot product then has no scalar tail.
    let stride = conv_patch_stride(terms);
    if x.len() < s.input_len()
        || w.len() < s.weight_len()
        || patches.len() < wd * stride
        || wrow.len() < stride
        || acc.len() < 2 * c_out * wd
        || y.len() < s.output_len()
        || k % 2 == 0
        || terms > MAX_CONV_TERMS
        || !(-128..=127).contains(&in_zp)
    {
        return Err(BufferTooSmall);
    }
    let (oh, ow) = (s.out_height(), s.out_width());
    let weights = &w[..s.weight_len()];
    // The fast kernel skips the −128 check (see `conv_dots_x4`): look once a call.
    let exact_fast = !weights.contains(&0x80);
    let fold =
        |o: usize| in_zp.wrapping_mul(weights[o * terms..(o + 1) * terms].iter().map(|&v| v as i8 as i32).sum::<i32>());
    // Each channel's bias with the zero point folded in, once a call for up to
    // `BIAS_CACHE` channels (1 KB of stack), else again for every row.
    let mut cached = [0i32; BIAS_CACHE];
    for (o, b) in cached.iter_mut().enumerate().take(c_out) {
        *b = bias(o).wrapping_sub(fold(o));
    }
    let bias_of = |o: usize| if o < BIAS_CACHE { cached[o] } else { bias(o).wrapping_sub(fold(o)) };
    // Weight rows `stride` long, read in place: a row runs into the next one, which the
    // patch's zero tail cancels. The rows that would run past the weights are copied,
    // zero-padded, into `wrow` (the last row, or the last few of very short rows).
    let spill = (0..c_out).find(|&o| o * terms + stride > weights.len()).unwrap_or(c_out);
    // (A layer with no terms, `stride` 0, copies nothing and takes the scalar arm below.)
    let copies = wrow.len().checked_div(stride).map_or(0, |n| n.min(c_out - spill));
    for (j, o) in (spill..spill + copies).enumerate() {
        let dst = &mut wrow[j * stride..(j + 1) * stride];
        dst[..terms].copy_from_slice(&weights[o * terms..(o + 1) * terms]);
        dst[terms..].fill(0);
    }
    let cols = 2 * ow;
    for py in 0..oh {
        for r in 0..2 {
            build_patches(s, x, in_zp as i8, 2 * py + r, stride, patches);
            let acc = &mut acc[r * c_out * wd..(r + 1) * c_out * wd];
            let mut o = 0;
            while o < c_out {
                let group = (c_out - o).min(4);
                let b: [i32; 4] = core::array::from_fn(|j| if j < group { bias_of(o + j) } else { 0 });
                let row = |o: usize| {
                    if o < spill {
                        weights.get(o * terms..o * terms + stride)
                    } else {
                        wrow.get((o - spill) * stride..(o - spill + 1) * stride)
                    }
                };
                let out = &mut acc[o * wd..(o + group) * wd];
                match (group, row(o), row(o + 1), row(o + 2), row(o + 3)) {
                    (4, Some(r0), Some(r1), Some(r2), Some(r3)) if stride > 0 => {
                        conv_dots_x4(&patches[..cols * stride], stride, [r0, r1, r2, r3], out, b, exact_fast);
                    }
                    _ => {
                        // A last group of fewer than four channels, or rows too long for `wrow`.
                        for j in 0..group {
                            let wr = &weights[(o + j) * terms..(o + j + 1) * terms];
                            for xx in 0..cols {
                                let d = dot_i8(&patches[xx * stride..xx * stride + terms], wr);
                                out[j * wd + xx] = d.wrapping_add(b[j]);
                            }
                        }
                    }
                }
                o += group;
            }
        }
        let (r0, r1) = acc.split_at(c_out * wd);
        for o in 0..c_out {
            let m = mult(o);
            let (a0, a1) = (&r0[o * wd..(o + 1) * wd], &r1[o * wd..(o + 1) * wd]);
            let out = &mut y[o * oh * ow + py * ow..o * oh * ow + (py + 1) * ow];
            for (px, v) in out.iter_mut().enumerate() {
                let best = a0[2 * px].max(a0[2 * px + 1]).max(a1[2 * px]).max(a1[2 * px + 1]);
                *v = requantize_i8(best, m, out_zp, true);
            }
        }
    }
    Ok(())
}

/// The dot products of `patches.len() / stride` consecutive patches with four weight rows
/// (each at least `stride` long; `stride` a multiple of 32), plus `bias`: patch `xx` with
/// row `j` goes to `out[j · out.len() / 4 + xx]`. AVX-512 VNNI runs four patches at a time
/// for any weights; AVX2 two at a time where `no_min_weight` (no weight of the rows is
/// −128, so it can skip the check); otherwise each patch goes through [`dot_i8_x4`]. Same
/// integers on every kernel.
fn conv_dots_x4(patches: &[i8], stride: usize, rows: [&[u8]; 4], out: &mut [i32], bias: [i32; 4], no_min_weight: bool) {
    for kernel in [DotKernel::Avx512Vnni, DotKernel::Avx2] {
        if (kernel != DotKernel::Avx2 || no_min_weight) && conv_dots_x4_on(kernel, patches, stride, rows, out, bias) {
            return;
        }
    }
    // The −128 check where AVX2 has it (a matrix with −128 weights on a CPU without VNNI).
    conv_dots_each(patches, stride, rows, out, bias, dot_i8_x4);
}

/// [`conv_dots_x4_on`] one patch at a time through `dot`.
fn conv_dots_each(
    patches: &[i8],
    stride: usize,
    rows: [&[u8]; 4],
    out: &mut [i32],
    bias: [i32; 4],
    dot: impl Fn(&[i8], [&[u8]; 4]) -> [i32; 4],
) {
    let cols = patches.len().checked_div(stride).unwrap_or(0);
    let to = out.len() / 4;
    let rows = rows.map(|r| &r[..stride.min(r.len())]);
    for xx in 0..cols.min(to) {
        let d = dot(&patches[xx * stride..(xx + 1) * stride], rows);
        for j in 0..4 {
            out[j * to + xx] = d[j].wrapping_add(bias[j]);
        }
    }
}

/// The convolution's dot products of [`conv_relu_pool`] (four weight rows against
/// `patches.len() / stride` patches, plus `bias`, patch `xx` with row `j` to
/// `out[j · out.len() / 4 + xx]`) on the named kernel; `false` (nothing written) where this
/// build or CPU cannot run it, or where a SIMD kernel does not take the shapes: a stride
/// that is not whole 32-byte chunks, rows shorter than it, an `out` too short. The AVX2
/// kernel is exact only where no weight is −128 (the caller checks);
/// [`DotKernel::Portable`] takes everything.
pub fn conv_dots_x4_on(
    kernel: DotKernel,
    patches: &[i8],
    stride: usize,
    rows: [&[u8]; 4],
    out: &mut [i32],
    bias: [i32; 4],
) -> bool {
    match kernel {
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        // SAFETY: the CPU supports AVX-512 F, BW and VNNI (checked first); the kernel checks
        // the stride, the rows and `out` itself, and declines what it cannot take.
        #[allow(unsafe_code)]
        DotKernel::Avx512Vnni => {
            kernel.is_available() && unsafe { vnni::conv_dots_x4(patches, stride, rows, out, bias) }
        }
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        // SAFETY: the CPU supports AVX2 (checked first); the kernel checks the shapes.
        #[allow(unsafe_code)]
        DotKernel::Avx2 => kernel.is_available() && unsafe { avx2::conv_dots_x4(patches, stride, rows, out, bias) },
        DotKernel::Portable => {
            conv_dots_each(patches, stride, rows, out, bias, |p, rows| rows.map(|r| dot_i8_portable(p, r)));
            true
        }
        #[cfg(not(all(feature = "std", target_arch = "x86_64")))]
        _ => false,
    }
}

/// The input patches of output row `yy` (of the pooled columns), laid out `[x][c][ky][kx]`
/// like a weight row, each `stride` long with a zero tail; outside the image they hold the
/// zero point `pad`. The caller has checked the buffer sizes.
fn build_patches(s: ConvShape, x: &[i8], pad: i8, yy: usize, stride: usize, patches: &mut [i8]) {
    let (h, wd, k, c_in) = (s.height, s.width, s.kernel, s.in_channels);
    let terms = c_in * k * k;
    let p = k / 2;
    let plane = h * wd;
    let cols = 2 * s.out_width();
    for c in 0..c_in {
        for ky in 0..k {
            let line = (c * k + ky) * k;
            let sy = (yy + ky).wrapping_sub(p);
            if sy >= h {
                for xx in 0..cols {
                    patches[xx * stride + line..xx * stride + line + k].fill(pad);
                }
                continue;
            }
            let start = c * plane + sy * wd;
            // Interior columns: one k-byte window of the source row each. Lines are written
            // in order and the zero tail last, so a window may be written 8 bytes wide: what
            // lands past it is the same patch's later lines or tail, written again after.
            // Only a window whose 8 bytes would cross into the next patch is copied exactly.
            let (lo, hi) = (p.min(cols), (wd + p + 1).saturating_sub(k).min(cols).max(p.min(cols)));
            let wide = k <= 8 && line + 8 <= stride;
            let mut xx = lo;
            if wide && lo < hi {
                // Whole 8-byte windows while both sides have them (all but the last few
                // columns of the last row): one move each, no per-column bounds checks.
                let dst = patches[lo * stride + line..].chunks_mut(stride);
                let src = x[start + lo - p..].windows(8);
                for (d, w) in dst.zip(src).take(hi - lo) {
                    let (Some(d), Ok(w)) = (d.get_mut(..8), <&[i8; 8]>::try_from(w)) else { break };
                    d.copy_from_slice(w);
                    xx += 1;
                }
            }
            for xx in xx..hi {
                let (from, at) = (start + xx - p, xx * stride + line);
                patches[at..at + k].copy_from_slice(&x[from..from + k]);
            }
            // Border columns: zero point outside the image.
            let src = &x[start..start + wd];
            for xx in (0..lo).chain(hi..cols) {
                let dst = &mut patches[xx * stride + line..xx * stride + line + k];
                for (kx, d) in dst.iter_mut().enumerate() {
                    let sx = (xx + kx).wrapping_sub(p);
                    *d = if sx < wd { src[sx] } else { pad };
                }
            }
        }
    }
    for xx in 0..cols {
        patches[xx * stride + terms..(xx + 1) * stride].fill(0);
    }
}
