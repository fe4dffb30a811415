//! `crossroom ensemble`: several policies of one shape, trained apart (other seeds, other
//! data), as one wider policy whose controls are the mean of theirs, frame for frame.
//!
//! The members share what they read (the same input, the same frozen encoder), so the
//! merged network reads it once: its first layer stacks the members' rows, every later
//! layer is block-diagonal (member k's units see only member k's units), and the last dense
//! layer sums the members' columns at weight 1/M. An LSTM stays an LSTM: its gate rows are
//! regrouped so that gate g of member k's unit j is gate g of the merged unit
//! (offset of k) + j, and its recurrent matrix is block-diagonal. The result is an
//! ordinary policy of the same architecture, one `LSTM` op per layer in ONNX, one int8 blob
//! for the firmware; nothing downstream knows it was several.
//!
//! Written here because no library merges trained networks: ONNX tools can run models side
//! by side, but the firmware's fixed-capacity int8 runner takes one network.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use crossroom_firmware::policy::blob::MAX_HIDDEN;
use crossroom_firmware::policy::float::{FloatDense, FloatLayer, FloatLstm, FloatPolicy};
use crossroom_train::onnx;

use crate::card::{EnsembleMember, ModelCard};
use crate::dataset::sha256_hex;
use crate::export::{read_model_file, write_policy};

/// Why policies could not be merged.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EnsembleError {
    /// Fewer than two members.
    #[error("an ensemble needs at least two policies, got {0}")]
    TooFew(usize),
    /// A member that differs from the first in what must be shared or matched.
    #[error("policy {member} differs from policy 0 in {what}")]
    Mismatch {
        /// The member's index.
        member: usize,
        /// What differs.
        what: String,
    },
    /// The merged LSTM is wider than the firmware's state holds.
    #[error("the merged LSTM would have {0} hidden units; the firmware holds at most {MAX_HIDDEN}")]
    TooWide(usize),
    /// The last layer is not dense (every policy this project writes ends in one).
    #[error("the last layer is not dense")]
    LastNotDense,
}

/// The policy whose controls are the mean of `members`' controls on every input sequence.
pub fn average(members: &[FloatPolicy]) -> Result<FloatPolicy, EnsembleError> {
    let Some(first) = members.first().filter(|_| members.len() >= 2) else {
        return Err(EnsembleError::TooFew(members.len()));
    };
    let mismatch = |member, what: &str| EnsembleError::Mismatch { member, what: what.into() };
    for (k, m) in members.iter().enumerate().skip(1) {
        if m.arch != first.arch {
            return Err(mismatch(k, "architecture"));
        }
        if m.input != first.input {
            return Err(mismatch(k, "input"));
        }
        if m.encoder != first.encoder {
            return Err(mismatch(k, "encoder (members must share one frozen encoder)"));
        }
        if m.layers.len() != first.layers.len() {
            return Err(mismatch(k, "layer count"));
        }
        for (i, (a, b)) in m.layers.iter().zip(&first.layers).enumerate() {
            let same = match (a, b) {
                (FloatLayer::Lstm(a), FloatLayer::Lstm(b)) => i > 0 || a.inputs == b.inputs,
                (FloatLayer::Dense(a), FloatLayer::Dense(b)) => a.relu == b.relu && (i > 0 || a.inputs == b.inputs),
                _ => false,
            };
            if !same {
                return Err(mismatch(k, &format!("layer {i}'s kind, inputs or activation")));
            }
        }
        if let (Some(FloatLayer::Dense(a)), Some(FloatLayer::Dense(b))) = (m.layers.last(), first.layers.last())
            && a.outputs != b.outputs
        {
            return Err(mismatch(k, "outputs"));
        }
    }
    let last = first.layers.len() - 1;
    if !matches!(first.layers[last], FloatLayer::Dense(_)) {
        return Err(EnsembleError::LastNotDense);
    }
    let n = members.len();
    // Each member's slice of the previous layer's merged outputs (layer 0: the shared input).
    let mut prev: Vec<(usize, usize)> = vec![(0, 0); n];
    let mut layers = Vec::with_capacity(first.layers.len());
    for i in 0..=last {
        let widths: Vec<usize> = members.iter().map(|m| out_width(&m.layers[i])).collect();
        let offsets: Vec<usize> = widths.iter().scan(0, |o, w| Some(std::mem::replace(o, *o + w))).collect();
        let inputs = if i == 0 { in_width(&first.layers[0]) } else { prev.iter().map(|p| p.1).sum() };
        let layer = match &first.layers[i] {
            FloatLayer::Lstm(_) => {
                let h: usize = widths.iter().sum();
                if h > MAX_HIDDEN {
                    return Err(EnsembleError::TooWide(h));
                }
                let mut l = FloatLstm {
                    inputs,
                    hidden: h,
                    wx: vec![0.0; 4 * h * inputs],
                    wh: vec![0.0; 4 * h * h],
                    b: vec![0.0; 4 * h],
                };
                for (k, m) in members.iter().enumerate() {
                    let FloatLayer::Lstm(src) = &m.layers[i] else { unreachable!("kinds checked above") };
                    let (hk, (c0, _)) = (src.hidden, if i == 0 { (0, inputs) } else { prev[k] });
                    for g in 0..4 {
                        for j in 0..hk {
                            let (from, to) = (g * hk + j, g * h + offsets[k] + j);
                            l.wx[to * inputs + c0..to * inputs + c0 + src.inputs]
                                .copy_from_slice(&src.wx[from * src.inputs..(from + 1) * src.inputs]);
                            l.wh[to * h + offsets[k]..to * h + offsets[k] + hk]
                                .copy_from_slice(&src.wh[from * hk..(from + 1) * hk]);
                            l.b[to] = src.b[from];
                        }
                    }
                }
                FloatLayer::Lstm(l)
            }
            FloatLayer::Dense(d0) => {
                // The last layer averages the members' controls; the others keep each
                // member's units apart.
                let (outputs, weight) =
                    if i == last { (d0.outputs, 1.0 / n as f32) } else { (widths.iter().sum(), 1.0) };
                let mut d = FloatDense {
                    inputs,
                    outputs,
                    w: vec![0.0; inputs * outputs],
                    b: vec![0.0; outputs],
                    relu: d0.relu,
                };
                for (k, m) in members.iter().enumerate() {
                    let FloatLayer::Dense(src) = &m.layers[i] else { unreachable!("kinds checked above") };
                    let c0 = if i == 0 { 0 } else { prev[k].0 };
                    let o0 = if i == last { 0 } else { offsets[k] };
                    for o in 0..src.outputs {
                        let row = (o0 + o) * inputs + c0;
                        for (dst, w) in d.w[row..row + src.inputs].iter_mut().zip(&src.w[o * src.inputs..]) {
                            *dst += weight * w;
                        }
                        d.b[o0 + o] += weight * src.b[o];
                    }
                }
                FloatLayer::Dense(d)
            }
        };
        prev = offsets.into_iter().zip(widths).collect();
        layers.push(layer);
    }
    let merged = FloatPolicy { arch: first.arch, input: first.input, encoder: first.encoder.clone(), layers };
    // The shapes follow by construction; a failure here is a bug in this function.
    merged.validate().map_err(|e| EnsembleError::Mismatch { member: 0, what: format!("the merged network: {e}") })?;
    Ok(merged)
}

fn in_width(l: &FloatLayer) -> usize {
    match l {
        FloatLayer::Dense(d) => d.inputs,
        FloatLayer::Lstm(l) => l.inputs,
    }
}

fn out_width(l: &FloatLayer) -> usize {
    match l {
        FloatLayer::Dense(d) => d.outputs,
        FloatLayer::Lstm(l) => l.hidden,
    }
}

/// What `crossroom ensemble` wrote.
#[derive(Debug, Clone)]
pub struct EnsembleWritten {
    /// The merged ONNX policy (its card beside it).
    pub out: PathBuf,
    /// The merged network's hidden width (the members' summed).
    pub hidden: usize,
    /// Members.
    pub members: usize,
}

impl std::fmt::Display for EnsembleWritten {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} policies → {} (+ {}), hidden {}; quantise it with `crossroom quantize --model {}`",
            self.members,
            self.out.display(),
            ModelCard::path_of(&self.out).display(),
            self.hidden,
            self.out.display()
        )
    }
}

/// `crossroom ensemble --model A.onnx --model B.onnx … --out E.onnx`: read the members and
/// their cards, merge them ([`average`]) and write the policy with a card that holds every
/// member's card and checksum.
pub fn ensemble(models: &[PathBuf], out: &Path) -> Result<EnsembleWritten> {
    let mut policies = Vec::with_capacity(models.len());
    let mut members = Vec::with_capacity(models.len());
    for m in models {
        let bytes = read_model_file(m).with_context(|| format!("reading {}", m.display()))?;
        policies.push(onnx::import(&bytes).with_context(|| m.display().to_string())?);
        let card_path = ModelCard::path_of(m);
        let card = ModelCard::load(&card_path).with_context(|| format!("the card of {}", m.display()))?;
        members.push(EnsembleMember {
            file: m.display().to_string(),
            sha256: sha256_hex(&bytes),
            card: Box::new(card),
        });
    }
    let merged = average(&policies)?;
    let mut architecture = members[0].card.architecture;
    architecture.hidden = members.iter().map(|m| m.card.architecture.hidden).sum();
    let mut card = ModelCard::new(architecture);
    card.frame_stride = members[0].card.frame_stride;
    card.recovery_cameras = members.iter().any(|m| m.card.recovery_cameras);
    card.ensemble = members;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    write_policy(out, &merged, card)?;
    Ok(EnsembleWritten { out: out.to_path_buf(), hidden: architecture.hidden, members: models.len() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crossroom_firmware::policy::{Arch, PolicyInput};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn values(r: &mut ChaCha8Rng, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| r.random_range(-scale..scale)).collect()
    }

    fn lstm_policy(r: &mut ChaCha8Rng, inputs: usize, hidden: usize, width: usize) -> FloatPolicy {
        let lstm = |r: &mut ChaCha8Rng, i: usize| {
            FloatLayer::Lstm(FloatLstm {
                inputs: i,
                hidden,
                wx: values(r, 4 * hidden * i, 0.5),
                wh: values(r, 4 * hidden * hidden, 0.4),
                b: values(r, 4 * hidden, 0.2),
            })
        };
        let dense = |r: &mut ChaCha8Rng, i: usize, o: usize, relu: bool| {
            FloatLayer::Dense(FloatDense {
                inputs: i,
                outputs: o,
                w: values(r, i * o, 0.5),
                b: values(r, o, 0.2),
                relu,
            })
        };
        let layers = vec![
            lstm(r, inputs),
            lstm(r, hidden),
            dense(r, hidden, width, true),
            dense(r, width, crossroom_firmware::policy::CONTROLS, false),
        ];
        FloatPolicy {
            arch: Arch::Lstm,
            input: PolicyInput::Features { strips: 1, features: inputs as u16 },
            encoder: None,
            layers,
        }
    }

    #[test]
    fn the_merged_lstm_steers_as_the_mean_of_its_members_frame_for_frame() {
        let mut r = ChaCha8Rng::seed_from_u64(7);
        // Members of different widths: the merge keeps each one's units apart.
        let members = [lstm_policy(&mut r, 9, 5, 4), lstm_policy(&mut r, 9, 3, 6), lstm_policy(&mut r, 9, 4, 2)];
        let merged = average(&members).expect("members of one shape merge");
        let FloatLayer::Lstm(l) = &merged.layers[0] else { panic!("an lstm first") };
        assert_eq!(l.hidden, 12);
        let mut states: Vec<_> = members.iter().map(FloatPolicy::new_state).collect();
        let mut state = merged.new_state();
        for frame in 0..40 {
            let x = values(&mut r, 9, 2.0);
            let mean = members.iter().zip(&mut states).fold([0.0f32; 6], |mut acc, (m, s)| {
                for (a, v) in acc.iter_mut().zip(m.step(s, &x)) {
                    *a += v / members.len() as f32;
                }
                acc
            });
            let got = merged.step(&mut state, &x);
            for (g, m) in got.iter().zip(&mean) {
                // f32 sums in another order: a few ulps of outputs near 1.
                assert!((g - m).abs() <= 1e-5, "frame {frame}: merged {got:?} against the members' mean {mean:?}");
            }
        }
    }

    #[test]
    fn policies_of_other_shapes_are_refused_naming_the_difference() {
        let mut r = ChaCha8Rng::seed_from_u64(8);
        let a = lstm_policy(&mut r, 9, 5, 4);
        assert_eq!(average(std::slice::from_ref(&a)), Err(EnsembleError::TooFew(1)));
        let other_input = lstm_policy(&mut r, 8, 5, 4);
        let e = average(&[a.clone(), other_input]).expect_err("another input");
        assert!(matches!(&e, EnsembleError::Mismatch { member: 1, what } if what.contains("input")), "{e}");
        let mut fewer = a.clone();
        fewer.layers.remove(1);
        assert!(matches!(average(&[a.clone(), fewer]), Err(EnsembleError::Mismatch { member: 1, .. })));
        let wide = lstm_policy(&mut r, 9, 200, 4);
        assert_eq!(average(&[wide.clone(), wide]), Err(EnsembleError::TooWide(400)));
    }
}
