//! What a policy takes from each camera frame, recorded in its blob (format version 3), its
//! ONNX metadata and its model card, so that nothing has to guess it from the input width.

use core::fmt;
use core::str::FromStr;

/// Features per image of the backbone the feature policies were trained on (MobileNetV2's
/// pooled features).
pub const BACKBONE_FEATURES: usize = 1280;

/// Width and height of the expert's clean depth image (the paper's depth baselines).
pub const DEPTH_IMAGE: (usize, usize) = (32, 24);

/// A policy's input, one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PolicyInput {
    /// Backbone features of the camera image cut into `strips` vertical strips of equal
    /// width, `features` per strip, left to right (`strips` = 1: the paper's pooled
    /// features). Text form `features:1280` or `features:3x1280`.
    Features {
        /// Vertical strips of the image.
        strips: u16,
        /// Features per strip.
        features: u16,
    },
    /// The expert's clean depth image, row-major (only the simulator has it). Text form
    /// `depth:32x24`.
    Depth {
        /// Width.
        width: u16,
        /// Height.
        height: u16,
    },
    /// The camera's RGB image resized to `width` × `height` (the end-to-end networks).
    /// Text form `rgb:128x72`.
    Rgb {
        /// Width.
        width: u16,
        /// Height.
        height: u16,
    },
}

impl PolicyInput {
    /// The paper's pooled backbone features (one strip of [`BACKBONE_FEATURES`]).
    pub const POOLED: PolicyInput = PolicyInput::Features { strips: 1, features: BACKBONE_FEATURES as u16 };
    /// The expert's 32 × 24 depth image.
    pub const DEPTH: PolicyInput = PolicyInput::Depth { width: DEPTH_IMAGE.0 as u16, height: DEPTH_IMAGE.1 as u16 };

    /// `strips` strips of [`BACKBONE_FEATURES`] features.
    pub const fn strips(strips: u16) -> Self {
        PolicyInput::Features { strips, features: BACKBONE_FEATURES as u16 }
    }

    /// Values the network reads per frame: strips × features, width × height, or
    /// 3 × width × height.
    pub const fn dim(&self) -> usize {
        match *self {
            PolicyInput::Features { strips, features } => strips as usize * features as usize,
            PolicyInput::Depth { width, height } => width as usize * height as usize,
            PolicyInput::Rgb { width, height } => 3 * width as usize * height as usize,
        }
    }

    /// The image (width, height) of an end-to-end policy.
    pub const fn image(&self) -> Option<(usize, usize)> {
        match *self {
            PolicyInput::Rgb { width, height } => Some((width as usize, height as usize)),
            _ => None,
        }
    }

    /// Whether every dimension is non-zero.
    pub const fn is_valid(&self) -> bool {
        match *self {
            PolicyInput::Features { strips: a, features: b }
            | PolicyInput::Depth { width: a, height: b }
            | PolicyInput::Rgb { width: a, height: b } => a > 0 && b > 0,
        }
    }

    /// What a policy written before inputs were recorded (blob versions 1 and 2, ONNX
    /// files without `crossroom.input`) takes: its image if it has an encoder, the depth
    /// image for exactly 768 inputs, whole strips of backbone features for a multiple of
    /// [`BACKBONE_FEATURES`], else `input_dim` features of one image. This is the rule the
    /// tools used to apply to the input width; new files say instead.
    pub fn legacy(input_dim: usize, image: Option<(usize, usize)>) -> Self {
        let dim16 = |v: usize| u16::try_from(v).unwrap_or(u16::MAX);
        match image {
            Some((w, h)) => PolicyInput::Rgb { width: dim16(w), height: dim16(h) },
            None if input_dim == PolicyInput::DEPTH.dim() => PolicyInput::DEPTH,
            None if input_dim > 0 && input_dim.is_multiple_of(BACKBONE_FEATURES) => {
                PolicyInput::strips(dim16(input_dim / BACKBONE_FEATURES))
            }
            None => PolicyInput::Features { strips: 1, features: dim16(input_dim) },
        }
    }
}

impl fmt::Display for PolicyInput {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            PolicyInput::Features { strips: 1, features } => write!(f, "features:{features}"),
            PolicyInput::Features { strips, features } => write!(f, "features:{strips}x{features}"),
            PolicyInput::Depth { width, height } => write!(f, "depth:{width}x{height}"),
            PolicyInput::Rgb { width, height } => write!(f, "rgb:{width}x{height}"),
        }
    }
}

/// A policy input that does not parse.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ParseInputError;

impl fmt::Display for ParseInputError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("expected a policy input such as features:1280, features:3x1280, depth:32x24 or rgb:128x72")
    }
}

impl core::error::Error for ParseInputError {}

impl FromStr for PolicyInput {
    type Err = ParseInputError;
    fn from_str(s: &str) -> Result<Self, ParseInputError> {
        let (kind, size) = s.split_once(':').ok_or(ParseInputError)?;
        let num = |v: &str| v.parse::<u16>().ok().filter(|&v| v > 0).ok_or(ParseInputError);
        let pair = |v: &str| -> Result<(u16, u16), ParseInputError> {
            let (a, b) = v.split_once('x').ok_or(ParseInputError)?;
            Ok((num(a)?, num(b)?))
        };
        match kind {
            "features" => match size.split_once('x') {
                None => Ok(PolicyInput::Features { strips: 1, features: num(size)? }),
                Some(_) => {
                    let (strips, features) = pair(size)?;
                    Ok(PolicyInput::Features { strips, features })
                }
            },
            "depth" => pair(size).map(|(width, height)| PolicyInput::Depth { width, height }),
            "rgb" => pair(size).map(|(width, height)| PolicyInput::Rgb { width, height }),
            _ => Err(ParseInputError),
        }
    }
}

// As its text form in model cards (`"input": "rgb:128x72"`): what a reader checks by eye.
#[cfg(feature = "serde")]
impl serde::Serialize for PolicyInput {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

#[cfg(feature = "serde")]
impl<'de> serde::Deserialize<'de> for PolicyInput {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = PolicyInput;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a policy input such as features:1280 or rgb:128x72")
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<PolicyInput, E> {
                v.parse().map_err(|_| E::invalid_value(serde::de::Unexpected::Str(v), &self))
            }
        }
        d.deserialize_str(V)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inputs_read_back_from_their_text() {
        for i in [
            PolicyInput::POOLED,
            PolicyInput::strips(3),
            PolicyInput::DEPTH,
            PolicyInput::Rgb { width: 128, height: 72 },
            PolicyInput::Features { strips: 1, features: 16 },
        ] {
            let mut buf = heapless::String::<32>::new();
            core::fmt::write(&mut buf, format_args!("{i}")).ok();
            assert_eq!(buf.parse::<PolicyInput>(), Ok(i), "{buf}");
        }
        for bad in ["", "features", "features:", "features:0", "rgb:128", "rgb:0x72", "lidar:3x3", "depth:32x24x1"] {
            assert_eq!(bad.parse::<PolicyInput>(), Err(ParseInputError), "{bad}");
        }
    }

    #[test]
    fn the_legacy_rule_is_the_old_width_guess() {
        assert_eq!(PolicyInput::legacy(1280, None), PolicyInput::POOLED);
        assert_eq!(PolicyInput::legacy(3 * 1280, None), PolicyInput::strips(3));
        assert_eq!(PolicyInput::legacy(768, None), PolicyInput::DEPTH);
        assert_eq!(PolicyInput::legacy(27648, Some((128, 72))), PolicyInput::Rgb { width: 128, height: 72 });
        assert_eq!(PolicyInput::legacy(16, None), PolicyInput::Features { strips: 1, features: 16 });
        assert_eq!(PolicyInput::strips(3).dim(), 3840);
    }
}
