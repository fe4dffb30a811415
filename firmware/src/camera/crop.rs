//! The trained camera's view inside a wider one (square pixels, centred optical axis).

use super::CameraError;

/// A rectangle of a frame, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CropRect {
    /// Left column.
    pub x: usize,
    /// Top row.
    pub y: usize,
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
}

/// Cuts a camera's image to the field of view the policy was trained on: the trained camera
/// saw `trained_hfov_deg` across an image of aspect `trained_aspect` (width : height); this
/// camera sees `camera_hfov_deg` across its own.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FovCrop {
    /// The real camera's horizontal field of view (degrees).
    pub camera_hfov_deg: f32,
    /// The trained (simulated) camera's horizontal field of view (degrees).
    pub trained_hfov_deg: f32,
    /// The trained camera's image width : height.
    pub trained_aspect: (u16, u16),
}

impl FovCrop {
    /// Check the angles (each within (1°, 170°)) and the aspect (non-zero).
    pub fn new(camera_hfov_deg: f32, trained_hfov_deg: f32, trained_aspect: (u16, u16)) -> Result<Self, String> {
        for (what, v) in [("camera", camera_hfov_deg), ("trained", trained_hfov_deg)] {
            if !(v.is_finite() && v > 1.0 && v < 170.0) {
                return Err(format!("{what} horizontal field of view {v}°: expected degrees within (1, 170)"));
            }
        }
        if trained_aspect.0 == 0 || trained_aspect.1 == 0 {
            return Err(format!("trained image aspect {}:{} has a zero side", trained_aspect.0, trained_aspect.1));
        }
        if camera_hfov_deg + 1e-3 < trained_hfov_deg {
            return Err(format!(
                "the camera sees {camera_hfov_deg}° across, less than the {trained_hfov_deg}° the policy was trained on: \
                 it would fly on a zoomed view (use a wider lens)"
            ));
        }
        Ok(FovCrop { camera_hfov_deg, trained_hfov_deg, trained_aspect })
    }

    /// The centred part of a `width × height` frame the trained camera would have seen.
    /// [`CameraError::FieldOfView`] when the frame is too short for it (its vertical field
    /// of view narrower than the trained camera's).
    pub fn rect(&self, width: usize, height: usize) -> Result<CropRect, CameraError> {
        let half = |deg: f32| (f64::from(deg).to_radians() / 2.0).tan();
        let f = (half(self.trained_hfov_deg) / half(self.camera_hfov_deg)).min(1.0);
        let w = ((width as f64 * f).round() as usize).clamp(1, width.max(1));
        let (aw, ah) = (f64::from(self.trained_aspect.0), f64::from(self.trained_aspect.1));
        let h = (w as f64 * ah / aw).round() as usize;
        // Half a pixel of slack: a 4:3 camera at the trained angle is not refused for rounding.
        if h == 0 || h > height + 1 || width == 0 {
            return Err(CameraError::FieldOfView);
        }
        let h = h.min(height);
        Ok(CropRect { x: (width - w) / 2, y: (height - h) / 2, width: w, height: h })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_trained_camera_is_not_cropped() {
        let c = FovCrop::new(80.0, 80.0, (4, 3)).expect("angles");
        assert_eq!(c.rect(160, 120), Ok(CropRect { x: 0, y: 0, width: 160, height: 120 }));
        assert_eq!(c.rect(640, 480), Ok(CropRect { x: 0, y: 0, width: 640, height: 480 }));
    }

    #[test]
    fn a_wide_camera_is_cut_to_the_trained_view() {
        // 120° across 1280 px: the 80° view is tan 40° / tan 60° of the width.
        let c = FovCrop::new(120.0, 80.0, (4, 3)).expect("angles");
        let r = c.rect(1280, 720).expect("fits");
        let want = (1280.0 * (40f64.to_radians().tan() / 60f64.to_radians().tan())).round() as usize;
        assert_eq!(r.width, want);
        assert_eq!(r.height, (want as f64 * 0.75).round() as usize);
        assert_eq!((r.x, r.y), ((1280 - r.width) / 2, (720 - r.height) / 2));
    }

    #[test]
    fn narrower_cameras_are_refused() {
        assert!(FovCrop::new(62.2, 80.0, (4, 3)).expect_err("narrow").contains("62.2°"));
        assert!(FovCrop::new(f32::NAN, 80.0, (4, 3)).is_err());
        assert!(FovCrop::new(90.0, 80.0, (4, 0)).is_err());
        // A 16:9 frame at the trained angle is too short for a 4:3 view.
        let c = FovCrop::new(80.0, 80.0, (4, 3)).expect("angles");
        assert_eq!(c.rect(1280, 720), Err(CameraError::FieldOfView));
        assert_eq!(c.rect(0, 0), Err(CameraError::FieldOfView));
    }
}
