//! Image augmentation for the end-to-end networks. The paper trains its end-to-end fc once
//! more on "the data augmented by a factor 8" without saying how; here each frame is seen
//! [`TrainConfig::augment`](crate::TrainConfig::augment) times an epoch, once as recorded
//! and otherwise under a random [`augment_frame`]: a mirror image (with the mirrored
//! control) and a change of exposure, contrast, colour balance and sensor noise. Each keeps
//! the expert's label exact: a mirror image is what the camera sees in the room reflected
//! through the drone's forward axis, where the expert flies the mirrored control; the
//! photometric changes leave the geometry, and so the expert, as it was.

use crossroom_firmware::policy::{CONTROLS, mirror_control};
use rand::Rng;

/// Chance that an augmented frame is mirrored.
pub const MIRROR_CHANCE: f64 = 0.5;
/// Largest exposure change, added to every value (images are in [0, 1]).
pub const MAX_BRIGHTNESS: f32 = 0.08;
/// Largest contrast change: values move away from (or toward) the image mean by a factor
/// in [1 − this, 1 + this].
pub const MAX_CONTRAST: f32 = 0.25;
/// Largest colour-balance change: each channel is scaled by a factor in [1 − this, 1 + this].
pub const MAX_CHANNEL_GAIN: f32 = 0.1;
/// Per-value sensor noise, uniform in [−this, this] (a standard deviation of about 0.02).
pub const MAX_NOISE: f32 = 0.035;

/// Augment one frame in place: `x` is the channel-major `[3][height][width]` image in [0, 1]
/// (as [`FloatEncoder::image_input`](crossroom_firmware::policy::float::FloatEncoder::image_input)
/// makes it) and `y` its 6 controls. Values are clamped to [0, 1] afterwards. Returns
/// whether the frame was mirrored (what goes with it, a depth target, must be too).
pub fn augment_frame(x: &mut [f32], y: &mut [f32; CONTROLS], width: usize, height: usize, rng: &mut impl Rng) -> bool {
    let plane = width * height;
    if x.len() != 3 * plane || width == 0 {
        return false;
    }
    let mirrored = rng.random_bool(MIRROR_CHANCE);
    if mirrored {
        for row in x.chunks_exact_mut(width) {
            row.reverse();
        }
        *y = mirror_control(*y);
    }
    let brightness = rng.random_range(-MAX_BRIGHTNESS..=MAX_BRIGHTNESS);
    let contrast = rng.random_range(1.0 - MAX_CONTRAST..=1.0 + MAX_CONTRAST);
    let mean = x.iter().sum::<f32>() / x.len() as f32;
    for channel in x.chunks_exact_mut(plane) {
        let gain = rng.random_range(1.0 - MAX_CHANNEL_GAIN..=1.0 + MAX_CHANNEL_GAIN);
        for v in channel {
            let noise = rng.random_range(-MAX_NOISE..=MAX_NOISE);
            *v = (((*v - mean) * contrast + mean) * gain + brightness + noise).clamp(0.0, 1.0);
        }
    }
    mirrored
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// A 4 × 2 image whose left half is dark and right half bright, and a control turning left.
    fn frame() -> (Vec<f32>, [f32; CONTROLS]) {
        let x = (0..3).flat_map(|_| (0..2).flat_map(|_| [0.1, 0.2, 0.8, 0.9])).collect();
        (x, [0.5, 0.3, 0.0, 0.2, -0.1, 0.4])
    }

    #[test]
    fn a_mirrored_frame_has_the_mirrored_control_and_a_plain_one_keeps_its_control() {
        let (mut mirrored, mut plain) = (0, 0);
        for seed in 0..64 {
            let (mut x, mut y) = frame();
            let said = augment_frame(&mut x, &mut y, 4, 2, &mut ChaCha8Rng::seed_from_u64(seed));
            assert!(x.iter().all(|v| (0.0..=1.0).contains(v)));
            let left: f32 = x.chunks_exact(4).map(|r| r[0] + r[1]).sum();
            let right: f32 = x.chunks_exact(4).map(|r| r[2] + r[3]).sum();
            assert_eq!(said, left > right, "seed {seed}: it says whether it mirrored");
            if left > right {
                assert_eq!(y, mirror_control(frame().1), "seed {seed}: the image is mirrored, so is the control");
                mirrored += 1;
            } else {
                assert_eq!(y, frame().1, "seed {seed}");
                plain += 1;
            }
            // The photometric change is small beside the image, and it is there.
            let (x0, _) = frame();
            let reference: Vec<f32> =
                if left > right { x0.chunks_exact(4).flat_map(|r| r.iter().rev().copied()).collect() } else { x0 };
            let change = x.iter().zip(&reference).map(|(a, b)| (a - b).abs()).sum::<f32>() / x.len() as f32;
            assert!(change > 0.0 && change < 0.2, "seed {seed}: mean change {change}");
        }
        assert!(mirrored > 16 && plain > 16, "{mirrored} mirrored and {plain} plain of 64");
    }

    #[test]
    fn the_same_seed_gives_the_same_frame() {
        let run = |seed| {
            let (mut x, mut y) = frame();
            augment_frame(&mut x, &mut y, 4, 2, &mut ChaCha8Rng::seed_from_u64(seed));
            (x, y)
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7).0, run(8).0);
    }

    #[test]
    fn a_frame_of_the_wrong_size_is_left_as_it_is() {
        let (mut x, mut y) = frame();
        augment_frame(&mut x, &mut y, 5, 2, &mut ChaCha8Rng::seed_from_u64(0));
        assert_eq!((x, y), frame());
    }
}
