//! Property tests of the int8 kernels against f32/f64 references, with named tolerances.

use crossroom_firmware::quant::{self, CELL_FRAC, GATE_FRAC, Multiplier, QParams};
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
/// LSTM hidden state after one update (one int8 step of 1/128 plus table error).
const HIDDEN_TOL: f32 = 1.0 / 128.0 + 3.0 * LUT_TOL as f32;

proptest! {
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
