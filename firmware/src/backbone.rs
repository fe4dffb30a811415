//! (feature `backbone`) The pretrained backbone: MobileNetV2 features through tract-onnx, and the
//! one preprocessing function shared by training (`crossroom features`) and flight
//! (`crossroom-fw`).

use std::fmt;
use std::path::Path;

use tract_onnx::prelude::*;

/// Feature size of the backbone.
pub const FEATURES: usize = crate::policy::input::BACKBONE_FEATURES;

/// ImageNet classes of the kept classifier.
pub const CLASSES: usize = 1000;
/// ImageNet channel means (RGB).
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB).
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Backbone errors.
#[derive(Debug)]
pub enum BackboneError {
    /// The model file is missing, corrupt or not the expected graph.
    Model {
        /// The file.
        path: String,
        /// tract's explanation.
        message: String,
    },
    /// The image does not match its stated size.
    BadImage {
        /// Bytes given.
        len: usize,
        /// Width × height × 3.
        expected: usize,
    },
    /// An image cannot be cut into this many strips.
    BadStrips {
        /// Strips asked for.
        strips: usize,
        /// The image's width.
        width: usize,
    },
    /// A batch of no images was asked for.
    BadBatch,
    /// Inference failed.
    Run(String),
}

impl fmt::Display for BackboneError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BackboneError::Model { path, message } => write!(f, "cannot load backbone {path}: {message}"),
            BackboneError::BadImage { len, expected } => {
                write!(f, "image has {len} bytes, expected {expected} (width × height × 3 RGB)")
            }
            BackboneError::BadStrips { strips, width } => {
                write!(f, "cannot cut a {width}-pixel-wide image into {strips} strips (1 to {width})")
            }
            BackboneError::BadBatch => write!(f, "a backbone batch holds at least one image"),
            BackboneError::Run(m) => write!(f, "backbone inference failed: {m}"),
        }
    }
}

impl std::error::Error for BackboneError {}

/// Bilinear resize (half-pixel centres) of an RGB8 image, row-major and top row first:
/// `put(x, y, channel, value 0..=255)` for every output sample.
fn bilinear(
    rgb: &[u8],
    width: usize,
    height: usize,
    out_w: usize,
    out_h: usize,
    mut put: impl FnMut(usize, usize, usize, f32),
) -> Result<(), BackboneError> {
    let expected = width * height * 3;
    if rgb.len() != expected || width == 0 || height == 0 {
        return Err(BackboneError::BadImage { len: rgb.len(), expected });
    }
    let coord = |i: usize, n_out: usize, n_in: usize| {
        let v = ((i as f32 + 0.5) * n_in as f32 / n_out as f32 - 0.5).clamp(0.0, (n_in - 1) as f32);
        let i0 = v.floor() as usize;
        (i0, (i0 + 1).min(n_in - 1), v - i0 as f32)
    };
    for y in 0..out_h {
        let (y0, y1, fy) = coord(y, out_h, height);
        for x in 0..out_w {
            let (x0, x1, fx) = coord(x, out_w, width);
            for c in 0..3 {
                let p = |yy: usize, xx: usize| rgb[(yy * width + xx) * 3 + c] as f32;
                let top = p(y0, x0) * (1.0 - fx) + p(y0, x1) * fx;
                let bot = p(y1, x0) * (1.0 - fx) + p(y1, x1) * fx;
                put(x, y, c, top * (1.0 - fy) + bot * fy);
            }
        }
    }
    Ok(())
}

/// RGB8 (row-major, top row first) → the backbone's input: bilinear resize (half-pixel
/// centres) to `out_w × out_h`, /255, ImageNet mean/std, NCHW. Training and flight both call
/// this, so the policy always sees the same preprocessing.
pub fn preprocess(
    rgb: &[u8],
    width: usize,
    height: usize,
    out_w: usize,
    out_h: usize,
) -> Result<Vec<f32>, BackboneError> {
    let mut out = vec![0.0f32; 3 * out_w * out_h];
    preprocess_into(rgb, width, height, out_w, out_h, &mut out)?;
    Ok(out)
}

/// [`preprocess`] into `out` (`3 × out_w × out_h` values), for a batch's slot.
fn preprocess_into(
    rgb: &[u8],
    width: usize,
    height: usize,
    out_w: usize,
    out_h: usize,
    out: &mut [f32],
) -> Result<(), BackboneError> {
    let plane = out_w * out_h;
    bilinear(rgb, width, height, out_w, out_h, |x, y, c, v| {
        out[c * plane + y * out_w + x] = (v / 255.0 - MEAN[c]) / STD[c];
    })
}

/// RGB8 resized the same way to `out_w × out_h` RGB8 (the end-to-end network's raw input,
/// 128 × 72 in the paper).
pub fn resize_rgb(
    rgb: &[u8],
    width: usize,
    height: usize,
    out_w: usize,
    out_h: usize,
) -> Result<Vec<u8>, BackboneError> {
    let mut out = vec![0u8; 3 * out_w * out_h];
    bilinear(rgb, width, height, out_w, out_h, |x, y, c, v| {
        out[(y * out_w + x) * 3 + c] = v.round().clamp(0.0, 255.0) as u8;
    })?;
    Ok(out)
}

/// Backbone outputs for one image.
#[derive(Debug, Clone, PartialEq)]
pub struct BackboneOutput {
    /// The 1280 pooled features.
    pub features: Vec<f32>,
    /// The 1000 ImageNet logits.
    pub logits: Vec<f32>,
}

/// One RGB8 image (row-major, top row first) of any size, as the backbone takes it.
#[derive(Debug, Clone, Copy)]
pub struct RgbView<'a> {
    /// `width × height × 3` bytes.
    pub data: &'a [u8],
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
}

/// MobileNetV2 on tract, optimised for one input size and a fixed batch of images a call.
pub struct Backbone {
    plan: std::sync::Arc<TypedRunnableModel>,
    width: usize,
    height: usize,
    batch: usize,
}

impl Backbone {
    /// Load the ONNX model and optimise it for `width × height` inputs (the size images are
    /// resized to), one image a call.
    pub fn load(path: &Path, width: usize, height: usize) -> Result<Self, BackboneError> {
        Self::load_batched(path, width, height, 1)
    }

    /// As [`Backbone::load`], optimised for `batch` images a call: [`Backbone::features`]
    /// runs its images `batch` at a time (the last call padded with zeros). Each image's
    /// features are the same, bit for bit, as one at a time (a test): the batch only shares
    /// the work of each layer between images.
    pub fn load_batched(path: &Path, width: usize, height: usize, batch: usize) -> Result<Self, BackboneError> {
        let err = |e: TractError| BackboneError::Model { path: path.display().to_string(), message: format!("{e:#}") };
        if !path.exists() {
            return Err(BackboneError::Model { path: path.display().to_string(), message: "no such file".into() });
        }
        if batch == 0 {
            return Err(BackboneError::BadBatch);
        }
        let plan = tract_onnx::onnx()
            .model_for_path(path)
            .map_err(err)?
            .with_input_fact(0, f32::fact([batch, 3, height, width]).into())
            .map_err(err)?
            .into_optimized()
            .map_err(err)?
            .into_runnable()
            .map_err(err)?;
        let b = Backbone { plan, width, height, batch };
        // Check the graph is the expected one: two outputs of the right sizes.
        let probe = b
            .run_preprocessed(vec![0.0; batch * 3 * width * height])
            .map_err(|e| BackboneError::Model { path: path.display().to_string(), message: e.to_string() })?;
        if probe.features.len() != batch * FEATURES || probe.logits.len() != batch * CLASSES {
            return Err(BackboneError::Model {
                path: path.display().to_string(),
                message: format!(
                    "outputs have {} and {} values for {batch} images, expected {FEATURES} and {CLASSES} each",
                    probe.features.len(),
                    probe.logits.len()
                ),
            });
        }
        Ok(b)
    }

    /// The input size the model is optimised for.
    pub fn input_size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Images a call (the plan's fixed batch dimension).
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// Features and logits of an RGB8 image of any size.
    pub fn run(&self, rgb: &[u8], width: usize, height: usize) -> Result<BackboneOutput, BackboneError> {
        let mut x = preprocess(rgb, width, height, self.width, self.height)?;
        // A batched plan takes its batch: the other images are zeros.
        x.resize(self.batch * x.len(), 0.0);
        let mut out = self.run_preprocessed(x)?;
        out.features.truncate(FEATURES);
        out.logits.truncate(CLASSES);
        Ok(out)
    }

    /// The features of every image, concatenated in order: `images.len()` × [`FEATURES`]
    /// values, [`Backbone::batch`] images a call.
    pub fn features(&self, images: &[RgbView<'_>]) -> Result<Vec<f32>, BackboneError> {
        let plane = 3 * self.width * self.height;
        let mut out = Vec::with_capacity(images.len() * FEATURES);
        for chunk in images.chunks(self.batch) {
            // The unused slots of the last call stay zero.
            let mut x = vec![0.0; self.batch * plane];
            for (img, slot) in chunk.iter().zip(x.chunks_exact_mut(plane)) {
                preprocess_into(img.data, img.width, img.height, self.width, self.height, slot)?;
            }
            let f = self.run_preprocessed(x)?.features;
            out.extend_from_slice(&f[..chunk.len() * FEATURES]);
        }
        Ok(out)
    }

    /// The features of an RGB8 image cut into `strips` vertical strips of equal width (the
    /// last takes the remainder), concatenated left to right: `strips` × [`FEATURES`]
    /// values. One strip is [`Backbone::run`]'s features. More keep where across the image
    /// a thing is, which the global pool averages away (on which side of a wall its opening
    /// lies); load the backbone at (`width / strips`, `height`) for them.
    pub fn strip_features(
        &self,
        rgb: &[u8],
        width: usize,
        height: usize,
        strips: usize,
    ) -> Result<Vec<f32>, BackboneError> {
        self.strip_features_of(&[RgbView { data: rgb, width, height }], strips)
    }

    /// [`Backbone::strip_features`] of every image, concatenated in order: `images.len()` ×
    /// `strips` × [`FEATURES`] values, the strips of all the images batched together.
    pub fn strip_features_of(&self, images: &[RgbView<'_>], strips: usize) -> Result<Vec<f32>, BackboneError> {
        for img in images {
            let expected = img.width * img.height * 3;
            if img.data.len() != expected {
                return Err(BackboneError::BadImage { len: img.data.len(), expected });
            }
            if strips == 0 || strips > img.width {
                return Err(BackboneError::BadStrips { strips, width: img.width });
            }
        }
        if strips == 1 {
            return self.features(images);
        }
        let mut cut: Vec<(Vec<u8>, usize, usize)> = Vec::with_capacity(images.len() * strips);
        for img in images {
            let (width, height) = (img.width, img.height);
            for k in 0..strips {
                let (x0, x1) = (k * width / strips, if k + 1 == strips { width } else { (k + 1) * width / strips });
                let mut strip = Vec::with_capacity((x1 - x0) * height * 3);
                for row in img.data.chunks_exact(width * 3) {
                    strip.extend_from_slice(&row[x0 * 3..x1 * 3]);
                }
                cut.push((strip, x1 - x0, height));
            }
        }
        let views: Vec<RgbView<'_>> =
            cut.iter().map(|(data, width, height)| RgbView { data, width: *width, height: *height }).collect();
        self.features(&views)
    }

    fn run_preprocessed(&self, x: Vec<f32>) -> Result<BackboneOutput, BackboneError> {
        let run = |e: TractError| BackboneError::Run(format!("{e:#}"));
        let input = tract_ndarray::Array4::from_shape_vec((self.batch, 3, self.height, self.width), x)
            .map_err(|e| BackboneError::Run(e.to_string()))?;
        let out = self.plan.run(tvec!(Tensor::from(input).into())).map_err(run)?;
        let take = |i: usize| -> Result<Vec<f32>, BackboneError> {
            let t = out.get(i).ok_or_else(|| BackboneError::Run(format!("missing output {i}")))?;
            Ok(t.to_plain_array_view::<f32>().map_err(run)?.iter().copied().collect())
        };
        Ok(BackboneOutput { features: take(0)?, logits: take(1)? })
    }
}

/// Index of the largest value.
pub fn argmax(v: &[f32]) -> usize {
    v.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map_or(0, |(i, _)| i)
}
