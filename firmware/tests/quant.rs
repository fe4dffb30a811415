//! Property tests of the int8 kernels against f32/f64 references, with named tolerances.

use crossroom_firmware::quant::{self, CELL_FRAC, ConvShape, GATE_FRAC, Multiplier, QParams};
use proptest::prelude::*;

/// Relative error of a Q31 multiplier.
const MULTIPLIER_REL_TOL: f64 = 1e-9;
/// A requantised dense output may differ from the exact-integer reference by this many
/// output steps (one rounding).
const DENSE_TOL_LSB: f32 = 1.0;
/// Sigmoid/tanh by table and interpolation vs f64, on Q3.12 inputs.
const LUT_TOL: f64 = 1e-3;
/// LSTM cell state after one update (cell steps of 2^-11 plus table error).
const CELL_TOL: f32 = 4.0 / (1 << CELL_FRAC) as f32 + 2.0 * LUT_TOL as f32;
/// A requantised convolution output (after ReLU and max-pool) may differ from the exact
/// reference by this many output steps (one rounding).
const CONV_TOL_LSB: f64 = 1.0;
/// LSTM hidden state after one update (one int8 step of 1/128 plus table error).
const HIDDEN_TOL: f32 = 1.0 / 128.0 + 3.0 * LUT_TOL as f32;

/// A xorshift byte stream from `seed` (the kernels' tests need any bytes, −128 included).
fn random_bytes(seed: u64) -> impl FnMut() -> u8 {
    let mut st = seed | 1;
    move || {
        st ^= st << 13;
        st ^= st >> 7;
        st ^= st << 17;
        (st >> 24) as u8
    }
}

proptest! {
    /// The dot products the policy runs (the AVX-512 VNNI or AVX2 kernels where the CPU has
    /// them, in std builds) equal the portable kernel the Cortex-M4F runs, exactly, for every
    /// input: any length (whole 32- or 64-byte chunks and a tail), any bytes, weights of −128
    /// included (the one value the AVX2 kernels' sign trick cannot negate).
    #[test]
    fn dot_products_equal_the_portable_kernel_bit_for_bit(
        n in 0usize..600,
        xlen in 0usize..700,
        minus128 in 0usize..3,
        seed in any::<u64>(),
    ) {
        let mut rnd = random_bytes(seed);
        let mut x: Vec<i8> = (0..n).map(|_| rnd() as i8).collect();
        let mut rows: Vec<Vec<u8>> = (0..4).map(|_| (0..n).map(|_| rnd()).collect()).collect();
        // Extremes: a −128 activation, and (in some cases) −128 weights.
        if n > 0 {
            let i = rnd() as usize % n;
            x[i] = i8::MIN;
        }
        for r in rows.iter_mut().take(minus128) {
            if n > 0 {
                let i = rnd() as usize % n;
                r[i] = 0x80;
            }
        }
        let r: [&[u8]; 4] = [&rows[0], &rows[1], &rows[2], &rows[3]];
        let portable = r.map(|w| quant::dot_i8_portable(&x, w));
        prop_assert_eq!(r.map(|w| quant::dot_i8(&x, w)), portable);
        prop_assert_eq!(quant::dot_i8_x4(&x, r), portable);
        // Each kernel this CPU has, by name (the chosen one above is only the fastest).
        for k in quant::DotKernel::ALL.into_iter().filter(|k| k.is_available()) {
            prop_assert_eq!(quant::dot_i8_x4_on(k, &x, r), Some(portable), "{:?}", k);
        }
        // Activations shorter or longer than the rows: the common length counts.
        let xl = xlen.min(n + 70);
        let xs: Vec<i8> = (0..xl).map(|k| x.get(k).copied().unwrap_or(-3)).collect();
        let want = r.map(|w| quant::dot_i8_portable(&xs, w));
        for k in quant::DotKernel::ALL.into_iter().filter(|k| k.is_available()) {
            prop_assert_eq!(quant::dot_i8_x4_on(k, &xs, r), Some(want), "{:?}, x {} long", k, xl);
        }
        // Rows of different lengths (a matrix's last group): each row its own length; the
        // SIMD kernels decline them.
        if n > 1 {
            let short: [&[u8]; 4] = [&rows[0], &rows[1][..n - 1], &rows[2], &[]];
            prop_assert_eq!(quant::dot_i8_x4(&x, short), short.map(|w| quant::dot_i8_portable(&x, w)));
            for k in [quant::DotKernel::Avx512Vnni, quant::DotKernel::Avx2] {
                prop_assert_eq!(quant::dot_i8_x4_on(k, &x, short), None);
            }
        }
        // The largest magnitudes: all −128 against −127, and against −128 (for VNNI all of
        // that sum is its −128 · Σx offset), on every kernel.
        let xs = vec![i8::MIN; n];
        for (w, each) in [(0x81u8, 128 * 127), (0x80u8, 128 * 128)] {
            let ws = vec![w; n];
            prop_assert_eq!(quant::dot_i8(&xs, &ws), quant::dot_i8_portable(&xs, &ws));
            prop_assert_eq!(quant::dot_i8_portable(&xs, &ws), each * n as i32);
            for k in quant::DotKernel::ALL.into_iter().filter(|k| k.is_available()) {
                prop_assert_eq!(quant::dot_i8_x4_on(k, &xs, [&ws; 4]), Some([each * n as i32; 4]), "{:?}", k);
            }
        }
    }

    #[test]
    fn conv_relu_pool_matches_real_convolution(
        in_c in 1usize..9,
        out_c in 1usize..10,
        k_i in 0usize..4,
        h in 2usize..11,
        w in 2usize..11,
        zp in -128i32..128,
        seed in any::<u64>(),
        with_minus128 in any::<bool>(),
        wrow_rows in 1usize..5,
    ) {
        let k = [1, 3, 5, 7][k_i];
        let s = ConvShape { in_channels: in_c, out_channels: out_c, kernel: k, height: h, width: w };
        let mut st = seed | 1;
        let mut rnd = move || { st ^= st << 13; st ^= st >> 7; st ^= st << 17; (st >> 33) as i64 };
        let xq: Vec<i8> = (0..s.input_len()).map(|_| (rnd() % 256 - 128) as i8).collect();
        // With −128 weights the layer takes the kernel that checks for them.
        let span = if with_minus128 { 256 } else { 255 };
        let mut wq: Vec<u8> = (0..s.weight_len()).map(|_| (rnd() % span - (span - 128)) as i8 as u8).collect();
        if with_minus128 {
            let i = rnd() as usize % wq.len();
            wq[i] = 0x80;
        }
        let bias: Vec<i32> = (0..out_c).map(|_| (rnd() % 20_001 - 10_000) as i32).collect();
        let (sx, sw) = (0.02f64, 0.01f64);
        let out_q = QParams::from_range(0.0, 60.0 * sx as f32 * sw as f32 * (in_c * k * k) as f32);
        let m = Multiplier::from_real(sx * sw / out_q.scale as f64).expect("range");
        let stride = quant::conv_patch_stride(in_c * k * k);
        // Scratch as a previous layer left it (garbage), and room in `wrow` for 1 to 4 of the
        // last rows (the policy's holds many).
        let mut patches = vec![-128i8; w * stride];
        let mut wrow = vec![0x80u8; wrow_rows * stride];
        let mut acc = vec![0x5a5a_5a5ai32; 2 * out_c * w];
        let mut y = vec![0i8; s.output_len()];
        quant::conv_relu_pool(s, &xq, zp, &wq, |o| bias[o], |_| m, out_q.zero_point, &mut patches, &mut wrow, &mut acc, &mut y).expect("fits");
        let (oh, ow, p) = (h / 2, w / 2, (k / 2) as i64);
        for o in 0..out_c {
            for py in 0..oh {
                for px in 0..ow {
                    // Bit for bit: the integer convolution written out term by term (the
                    // image's border contributes nothing at its zero point), pooled, then
                    // requantised as the kernel does.
                    let mut exact = i32::MIN;
                    for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                        let (yy, xx) = ((2 * py + dy) as i64, (2 * px + dx) as i64);
                        let mut v = bias[o];
                        for c in 0..in_c {
                            for ky in 0..k as i64 {
                                for kx in 0..k as i64 {
                                    let (sy, sxp) = (yy + ky - p, xx + kx - p);
                                    if sy < 0 || sxp < 0 || sy >= h as i64 || sxp >= w as i64 { continue; }
                                    let xv = xq[c * h * w + sy as usize * w + sxp as usize] as i32 - zp;
                                    v += xv * wq[((o * in_c + c) * k + ky as usize) * k + kx as usize] as i8 as i32;
                                }
                            }
                        }
                        exact = exact.max(v);
                    }
                    prop_assert_eq!(y[o * oh * ow + py * ow + px], quant::requantize_i8(exact, m, out_q.zero_point, true));
                    let mut best = f64::NEG_INFINITY;
                    for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                        let (yy, xx) = ((2 * py + dy) as i64, (2 * px + dx) as i64);
                        let mut v = bias[o] as f64 * sx * sw;
                        for c in 0..in_c {
                            for ky in 0..k as i64 {
                                for kx in 0..k as i64 {
                                    let (sy, sxp) = (yy + ky - p, xx + kx - p);
                                    if sy < 0 || sxp < 0 || sy >= h as i64 || sxp >= w as i64 { continue; }
                                    let xv = (xq[c * h * w + sy as usize * w + sxp as usize] as i32 - zp) as f64 * sx;
                                    let wv = wq[((o * in_c + c) * k + ky as usize) * k + kx as usize] as i8 as f64 * sw;
                                    v += xv * wv;
                                }
                            }
                        }
                        best = best.max(v);
                    }
                    let want = (best.max(0.0) / out_q.scale as f64).min(127.0 - out_q.zero_point as f64);
                    let got = (y[o * oh * ow + py * ow + px] as i32 - out_q.zero_point) as f64;
                    prop_assert!((got - want).abs() <= CONV_TOL_LSB + 1e-6, "o {o} ({py},{px}): got {got} want {want}");
                }
            }
        }
        // Buffers too small are refused, not indexed out of bounds.
        prop_assert!(quant::conv_relu_pool(s, &xq[..s.input_len() - 1], zp, &wq, |o| bias[o], |_| m, 0, &mut patches, &mut wrow, &mut acc, &mut y).is_err());
        prop_assert!(quant::conv_relu_pool(s, &xq, zp, &wq, |o| bias[o], |_| m, 0, &mut patches[1..], &mut wrow, &mut acc, &mut y).is_err());
    }

    /// A matrix-vector product (the LSTM's gates, a dense layer) equals the portable kernel
    /// row by row, on the dispatching entry point and on every kernel this CPU has that
    /// takes the shapes: any row count (blocks of sixteen rows, then a last group of one to
    /// three rows), any row length
    /// (a tail of 0 to 31 bytes past the whole chunks), an activation vector shorter or
    /// longer than the rows, a matrix that does not hold every row, and matrices with and without −128
    /// weights (the AVX2 kernel takes only those without).
    #[test]
    fn matrix_vector_products_equal_the_portable_kernel(
        rows in 0usize..72,
        cols in 0usize..300,
        extra in 0usize..5,
        missing in 0usize..2,
        min_free in any::<bool>(),
        seed in any::<u64>(),
    ) {
        let mut rnd = random_bytes(seed);
        // Activations two shorter than the rows to two longer.
        let x: Vec<i8> = (0..(cols + extra).saturating_sub(2)).map(|_| rnd() as i8).collect();
        let held = rows.saturating_sub(missing);
        let w: Vec<u8> = (0..held * cols).map(|_| match rnd() { 0x80 if min_free => 0x81, b => b }).collect();
        let m = quant::WeightRows::new(&w, cols);
        prop_assert_eq!(m.holds_min(), w.contains(&0x80));
        let want: Vec<i32> =
            (0..rows).map(|r| quant::dot_i8_portable(&x, w.get(r * cols..(r + 1) * cols).unwrap_or(&[]))).collect();
        let mut out = vec![7i32; rows];
        quant::dot_i8_rows(&x, m, &mut out);
        prop_assert_eq!(&out, &want);
        for k in quant::DotKernel::ALL {
            let mut out = vec![7i32; rows];
            if quant::dot_i8_rows_on(k, &x, m, &mut out) {
                prop_assert_eq!(&out, &want, "{:?}", k);
            } else {
                prop_assert!(out.iter().all(|&y| y == 7), "{:?} declined but wrote", k);
                // Only a SIMD kernel declines, and only for a reason it names.
                prop_assert!(k != quant::DotKernel::Portable);
                prop_assert!(
                    !k.is_available()
                        || m.rows() < rows
                        || x.len() < cols
                        || (k == quant::DotKernel::Avx2 && (cols < 32 || m.holds_min()))
                );
            }
        }
    }

    /// The convolution's dot products (four weight rows against a row of patches, plus the
    /// bias) equal their definition on every kernel this CPU has: strides of one to twelve
    /// 32-byte halves (so VNNI's 64-byte chunks end in a half chunk or not), any patch
    /// count (blocks of four and a last one to three), rows that run on past the stride as
    /// the convolution reads them in place, and any bytes, −128 weights included where the
    /// kernel takes them (AVX2 only without). Every kernel the CPU has takes these shapes.
    #[test]
    fn conv_dot_products_equal_the_portable_kernel(
        halves in 1usize..13,
        patches in 0usize..11,
        overrun in 0usize..70,
        min_free in any::<bool>(),
        bias in any::<[i32; 4]>(),
        seed in any::<u64>(),
    ) {
        let mut rnd = random_bytes(seed);
        let stride = 32 * halves;
        let p: Vec<i8> = (0..patches * stride).map(|_| rnd() as i8).collect();
        let rows: Vec<Vec<u8>> = (0..4)
            .map(|_| (0..stride + overrun).map(|_| match rnd() { 0x80 if min_free => 0x81, b => b }).collect())
            .collect();
        let holds_min = rows.iter().any(|r| r[..stride].contains(&0x80));
        let r = [&rows[0][..], &rows[1][..], &rows[2][..], &rows[3][..]];
        let (p_ref, rows_ref) = (&p, &rows);
        let want: Vec<i32> = (0..4)
            .flat_map(|j| {
                (0..patches).map(move |xx| {
                    let patch = &p_ref[xx * stride..(xx + 1) * stride];
                    quant::dot_i8_portable(patch, &rows_ref[j][..stride]).wrapping_add(bias[j])
                })
            })
            .collect();
        for k in quant::DotKernel::ALL {
            let mut out = vec![7i32; 4 * patches];
            let took = quant::conv_dots_x4_on(k, &p, stride, r, &mut out, bias);
            prop_assert!(took || !k.is_available(), "{:?} declined", k);
            if took && !(k == quant::DotKernel::Avx2 && holds_min) {
                prop_assert_eq!(&out, &want, "{:?}", k);
            }
        }
    }

    /// The branch-free quantiser equals its definition, round(x / scale) + zero point clamped
    /// to int8 (the zero point for non-finite x), for every bit pattern of x: tiny, huge,
    /// subnormal, ±0, ±∞ and NaN included, and any zero point (the blob's are in −128..=127).
    #[test]
    fn quantize_equals_its_definition(
        bits in any::<u32>(),
        scale_bits in any::<u32>(),
        zp in prop_oneof![-128i32..=127, any::<i32>()],
    ) {
        let x = f32::from_bits(bits);
        let scale = f32::from_bits(scale_bits).abs();
        prop_assume!(scale.is_finite() && scale > 0.0);
        let q = QParams { scale, zero_point: zp };
        let want = if x.is_finite() { quant::round_i32(x / scale).saturating_add(zp) } else { zp }.clamp(-128, 127);
        prop_assert_eq!(q.quantize(x) as i32, want, "x {} scale {}", x, scale);
    }

    /// The input layer's quantiser over a whole slice (sixteen lanes at a time on AVX-512)
    /// equals [`QParams::quantize`] value by value: any length (a partial last group), any
    /// bit pattern (NaN, infinities and values far past int8 among them), any scale (0, NaN
    /// and infinities too) and any zero point, the saturating add at i32's ends included.
    #[test]
    fn quantize_into_equals_quantize_value_by_value(
        n in 0usize..70,
        out_len in 0usize..70,
        scale_bits in prop_oneof![any::<u32>(), 1u32..0x7f7f_ffff, Just(0u32), Just(1.0f32.to_bits()), Just(f32::NAN.to_bits()), Just(f32::INFINITY.to_bits())],
        zp in prop_oneof![-128i32..=127, any::<i32>(), Just(i32::MIN), Just(i32::MAX)],
        seed in any::<u64>(),
    ) {
        let mut rnd = random_bytes(seed);
        let x: Vec<f32> = (0..n)
            .map(|k| match k % 9 {
                0 => f32::from_bits(u32::from_le_bytes([rnd(), rnd(), rnd(), rnd()])),
                1 => (rnd() as i8) as f32 * 0.37,
                2 => [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -0.0, 0.0, 2.1e9, -2.2e9, 0.5, -0.5, 2_147_483_648.0, -2_147_483_648.0, 3e9, -3e9][rnd() as usize % 13],
                _ => ((rnd() as i8) as f32 - 0.5) * 0.003 * (1 + rnd() % 8) as f32,
            })
            .collect();
        let q = QParams { scale: f32::from_bits(scale_bits), zero_point: zp };
        let mut got = vec![99i8; out_len];
        q.quantize_into(&x, &mut got);
        for (k, g) in got.iter().enumerate() {
            let want = if k < n { q.quantize(x[k]) } else { 99 };
            prop_assert_eq!(*g, want, "value {} ({:e}) of {}, scale {:e}, zp {}", k, x.get(k).copied().unwrap_or(0.0), n, q.scale, zp);
        }
    }

    /// The LSTM cell update (compiled for AVX-512 where the CPU has it) equals the portable
    /// code the Cortex-M4F runs: any width, any gate pre-activations and cell states (the
    /// tables' ends and the cell's saturation included).
    #[test]
    fn lstm_cell_equals_the_portable_cell(n in 0usize..140, seed in any::<u64>()) {
        let mut rnd = random_bytes(seed);
        let mut word = move || i16::from_le_bytes([rnd(), rnd()]);
        let gates: Vec<i16> = (0..4 * n).map(|k| if k % 7 == 0 { [i16::MIN, i16::MAX][k % 2] } else { word() }).collect();
        let c0: Vec<i16> = (0..n).map(|_| word()).collect();
        let (mut c, mut h) = (c0.clone(), vec![0i8; n]);
        let (mut c_ref, mut h_ref) = (c0, vec![0i8; n]);
        quant::lstm_cell(&gates, &mut c, &mut h);
        quant::lstm_cell_portable(&gates, &mut c_ref, &mut h_ref);
        prop_assert_eq!((c, h), (c_ref, h_ref));
    }

    /// A block of LSTM gate pre-activations (sixteen at a time on AVX-512, then eight on
    /// AVX2) equals the gate-by-gate definition: any block length (groups of sixteen, of
    /// eight, and a last few gates), any accumulators,
    /// multipliers and shifts beyond the blob's range on both sides (left shifts, shifts
    /// past 62), and tables that run short (zeros past their ends).
    #[test]
    fn gate_preactivations_equal_the_gate_by_gate_definition(
        n in 0usize..72,
        short in 0usize..3,
        blob_range in any::<bool>(),
        seed in any::<u64>(),
    ) {
        let mut rnd = random_bytes(seed);
        let mut word = move || u32::from_le_bytes([rnd(), rnd(), rnd(), rnd()]);
        let mut acc = |big: bool| { let v = word() as i32; if big { v } else { v >> 12 } };
        let ax: Vec<i32> = (0..n).map(|k| acc(k % 5 == 0)).collect();
        let ah: Vec<i32> = (0..n).map(|k| acc(k % 7 == 0)).collect();
        let bias: Vec<i32> = (0..n).map(|_| acc(false)).collect();
        // The blob's multipliers are non-negative; any i32 is taken, i32::MIN with itself (the
        // largest product, 2^62) included.
        let mult: Vec<i32> = (0..2 * n)
            .map(|k| match k % 11 { 0 => i32::MIN, 1 => i32::MAX, _ if blob_range => acc(true) & i32::MAX, _ => acc(true) })
            .collect();
        let ax: Vec<i32> = ax.iter().enumerate().map(|(k, &v)| if k % 11 == 0 { i32::MIN } else { v }).collect();
        // The blob's shifts (−31..=62; AVX2 takes −30 on) or wider, for the fallbacks, up to
        // i32's ends (where 31 + shift wraps in a 32-bit lane).
        let span = if blob_range { (-30, 62) } else { (-40, 80) };
        let shift: Vec<i32> = (0..2 * n)
            .map(|k| match k % 13 {
                12 if !blob_range => i32::MAX - (k as i32 % 40),
                11 if !blob_range => i32::MIN + (k as i32 % 3),
                _ => span.0 + (acc(false) & 0x7F) % (span.1 - span.0 + 1),
            })
            .collect();
        let le = |v: &[i32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let m = n.saturating_sub(short);
        let (b, mx, sx, mh, sh) = (le(&bias), le(&mult[..n]), le(&shift[..n]), le(&mult[n..]), le(&shift[n..n + m]));
        let t = quant::GateTables { bias: &b, mult_x: &mx, shift_x: &sx, mult_h: &mh, shift_h: &sh };
        // Three gates more than the accumulators hold: they stay as they were.
        let mut out = vec![-7i16; n + 3];
        quant::gate_preactivations(&ax, &ah, t, &mut out);
        prop_assert_eq!(&out[n..], &[-7i16; 3][..]);
        for g in 0..n {
            let at = |v: &[i32], k: usize, len: usize| if k < len { v[k] } else { 0 };
            let want = quant::gate_preactivation(
                ax[g],
                bias[g],
                Multiplier { mult: mult[g], shift: shift[g] },
                ah[g],
                Multiplier { mult: mult[n + g], shift: at(&shift[n..], g, m) },
            );
            prop_assert_eq!(out[g], want, "gate {} of {}", g, n);
        }
    }

    /// The largest pair sums `vpmaddubsw` can meet without −128 weights: activations all
    /// −128 against weights all +127 or all −127, on every tail length, stay exact.
    #[test]
    fn matrix_vector_products_at_the_largest_pair_sums(chunks in 1usize..5, tail in 0usize..32, neg in any::<bool>()) {
        let cols = 32 * chunks + tail;
        let x = vec![-128i8; cols];
        let wv = if neg { -127i8 } else { 127 } as u8;
        let w = vec![wv; 6 * cols];
        let m = quant::WeightRows::new(&w, cols);
        prop_assert!(!m.holds_min());
        let want = -128 * (wv as i8 as i32) * cols as i32;
        for k in quant::DotKernel::ALL {
            let mut out = [0i32; 6];
            if quant::dot_i8_rows_on(k, &x, m, &mut out) {
                prop_assert_eq!(out, [want; 6], "{:?}", k);
            }
        }
    }

    /// Rows from a later first row, and rows past the end, as the policy's blocks take them.
    #[test]
    fn weight_rows_slice_by_row(rows in 0usize..20, cols in 1usize..70, first in 0usize..25, seed in any::<u64>()) {
        let mut rnd = random_bytes(seed);
        let w: Vec<u8> = (0..rows * cols).map(|_| rnd()).collect();
        let m = quant::WeightRows::new(&w, cols);
        prop_assert_eq!(m.rows(), rows);
        let tail = m.from_row(first);
        prop_assert_eq!(tail.rows(), rows.saturating_sub(first));
        prop_assert_eq!(tail.holds_min(), m.holds_min());
        for r in 0..rows + 2 {
            prop_assert_eq!(tail.row(r), w.get((first + r) * cols..(first + r + 1) * cols).unwrap_or(&[]));
        }
    }

    #[test]
    fn multipliers_represent_reals(real in 1e-9f64..1e3) {
        let m = Multiplier::from_real(real).expect("in range");
        prop_assert!((m.to_real() - real).abs() / real < MULTIPLIER_REL_TOL);
        prop_assert!(m.mult >= 1 << 30);
    }

    #[test]
    fn multiplier_apply_rounds_like_f64(real in 1e-6f64..10.0, x in -1_000_000i32..1_000_000) {
        let m = Multiplier::from_real(real).expect("in range");
        let exact = x as f64 * m.to_real();
        prop_assert!((m.apply(x) as f64 - exact).abs() <= 0.5 + 1e-6, "{} vs {exact}", m.apply(x));
    }

    #[test]
    fn dense_int8_matches_integer_exact_reference(
        inputs in 1usize..300,
        outputs in 1usize..24,
        seed in any::<u64>(),
        relu in any::<bool>(),
    ) {
        let mut s = seed | 1;
        let mut rnd = || { s ^= s << 13; s ^= s >> 7; s ^= s << 17; ((s >> 11) as f64 / (1u64 << 53) as f64) as f32 };
        let x: Vec<f32> = (0..inputs).map(|_| rnd() * 6.0 - 2.0).collect();
        let w: Vec<f32> = (0..inputs * outputs).map(|_| rnd() * 2.0 - 1.0).collect();
        let xq_p = QParams::from_range(-2.0, 4.0);
        let xq: Vec<i8> = x.iter().map(|&v| xq_p.quantize(v)).collect();
        let sw = 1.0 / 127.0;
        let wq: Vec<u8> = w.iter().map(|&v| quant::round_i32(v / sw).clamp(-127, 127) as i8 as u8).collect();
        let yq_p = QParams::from_range(-8.0, 8.0);
        let m = Multiplier::from_real(xq_p.scale as f64 * sw as f64 / yq_p.scale as f64).expect("range");
        for o in 0..outputs {
            let row = &wq[o * inputs..(o + 1) * inputs];
            let zp_fold: i32 = row.iter().map(|&b| b as i8 as i32).sum::<i32>() * xq_p.zero_point;
            let acc = quant::dot_i8(&xq, row) - zp_fold;
            let y = quant::requantize_i8(acc, m, yq_p.zero_point, relu);
            // Exact reference on the dequantised operands.
            let exact: f64 = xq.iter().zip(row).map(|(&a, &b)| (a as i32 - xq_p.zero_point) as f64 * xq_p.scale as f64 * (b as i8 as f64) * sw as f64).sum();
            let exact = if relu { exact.max(0.0) } else { exact };
            let want = (exact / yq_p.scale as f64).clamp(-128.0 - yq_p.zero_point as f64, 127.0 - yq_p.zero_point as f64);
            let got = (y as i32 - yq_p.zero_point) as f64;
            prop_assert!((got - want).abs() <= DENSE_TOL_LSB as f64 + 1e-6, "out {o}: got {got} want {want}");
        }
    }

    #[test]
    fn sigmoid_and_tanh_tables_match_f64(x in i16::MIN..=i16::MAX) {
        let r = x as f64 / (1 << GATE_FRAC) as f64;
        let s = quant::sigmoid_q15(x) as f64 / 32767.0;
        let t = quant::tanh_q15(x) as f64 / 32767.0;
        prop_assert!((s - 1.0 / (1.0 + (-r).exp())).abs() < LUT_TOL, "sigmoid({r}) = {s}");
        prop_assert!((t - r.tanh()).abs() < LUT_TOL, "tanh({r}) = {t}");
    }

    #[test]
    fn lstm_cell_matches_f32(
        units in 1usize..16,
        gates in proptest::collection::vec(-7.9f32..7.9, 64),
        cells in proptest::collection::vec(-4.0f32..4.0, 16),
    ) {
        let gq: Vec<i16> = (0..4 * units).map(|k| quant::round_i32(gates[k] * (1 << GATE_FRAC) as f32) as i16).collect();
        let mut c: Vec<i16> = (0..units).map(|u| quant::round_i32(cells[u] * (1 << CELL_FRAC) as f32) as i16).collect();
        let mut h = vec![0i8; units];
        let c0: Vec<f32> = c.iter().map(|&v| v as f32 / (1 << CELL_FRAC) as f32).collect();
        quant::lstm_cell(&gq, &mut c, &mut h);
        let sig = |v: f32| 1.0 / (1.0 + (-v).exp());
        for u in 0..units {
            let g = |k: usize| gq[k * units + u] as f32 / (1 << GATE_FRAC) as f32;
            let cf = sig(g(2)) * c0[u] + sig(g(0)) * g(3).tanh();
            let hf = sig(g(1)) * cf.tanh();
            let (cg, hg) = (c[u] as f32 / (1 << CELL_FRAC) as f32, h[u] as f32 / 128.0);
            prop_assert!((cg - cf).abs() <= CELL_TOL, "c: {cg} vs {cf}");
            prop_assert!((hg - hf).abs() <= HIDDEN_TOL, "h: {hg} vs {hf}");
        }
    }
}

#[test]
fn a_convolution_with_no_input_channels_gives_its_biases() {
    // No terms: every output is its channel's bias through ReLU and requantisation.
    let s = ConvShape { in_channels: 0, out_channels: 5, kernel: 1, height: 2, width: 2 };
    let m = Multiplier::from_real(0.5).expect("range");
    let bias = [-4, 0, 6, 100, 1000];
    let (mut patches, mut wrow, mut acc, mut y) = ([0i8; 0], [0u8; 0], [7i32; 20], [0i8; 5]);
    quant::conv_relu_pool(s, &[], 0, &[], |o| bias[o], |_| m, -128, &mut patches, &mut wrow, &mut acc, &mut y)
        .expect("empty layer");
    let want: Vec<i8> = bias.iter().map(|&b| quant::requantize_i8(b, m, -128, true)).collect();
    assert_eq!(y.to_vec(), want);
}
