//! The expert's Kinect-like depth camera, by rapier ray casts (see the module docs of
//! [`crate::camera`] for why).

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::vehicle::Physics;

/// Depth camera configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DepthConfig {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Horizontal field of view (degrees).
    pub hfov_deg: f32,
    /// Vertical field of view (degrees).
    pub vfov_deg: f32,
    /// Maximum range (m); farther surfaces read as `range`.
    pub range: f32,
}

impl Default for DepthConfig {
    fn default() -> Self {
        DepthConfig { width: 32, height: 24, hfov_deg: 58.0, vfov_deg: 45.0, range: 4.0 }
    }
}

/// A depth image: planar depth (distance along the optical axis) per pixel, row-major, top
/// row first, clipped at the camera's range.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthImage {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Range the image was clipped at.
    pub range: f32,
    /// Depth values.
    pub data: Vec<f32>,
}

impl DepthImage {
    /// Depth at column `u`, row `v`.
    pub fn at(&self, u: u32, v: u32) -> f32 {
        self.data[(v * self.width + u) as usize]
    }

    /// The image for people to look at: grey, near bright, the range and beyond black.
    pub fn to_grey(&self) -> crate::camera::render::RgbImage {
        let range = if self.range > 0.0 { self.range } else { 1.0 };
        let grey = |v: f32| (255.0 * (1.0 - v / range)).clamp(0.0, 255.0) as u8;
        crate::camera::render::RgbImage {
            width: self.width,
            height: self.height,
            data: self.data.iter().flat_map(|&v| [grey(v); 3]).collect(),
        }
    }
}

/// The depth camera: precomputed ray directions in the camera frame.
#[derive(Debug, Clone)]
pub struct DepthCamera {
    config: DepthConfig,
    /// Camera-frame (FLU) ray direction per pixel, forward component 1.
    rays: Vec<Vector3<f32>>,
}

impl DepthCamera {
    /// Build the ray table for `config`.
    pub fn new(config: DepthConfig) -> Self {
        let (th, tv) = ((config.hfov_deg.to_radians() / 2.0).tan(), (config.vfov_deg.to_radians() / 2.0).tan());
        let mut rays = Vec::with_capacity((config.width * config.height) as usize);
        for v in 0..config.height {
            for u in 0..config.width {
                let sx = 2.0 * (u as f32 + 0.5) / config.width as f32 - 1.0;
                let sy = 1.0 - 2.0 * (v as f32 + 0.5) / config.height as f32;
                rays.push(Vector3::new(1.0, -sx * th, sy * tv));
            }
        }
        DepthCamera { config, rays }
    }

    /// Configuration.
    pub fn config(&self) -> &DepthConfig {
        &self.config
    }

    /// The camera-frame direction (forward component 1) of pixel `i`.
    pub fn ray(&self, i: usize) -> Vector3<f32> {
        self.rays[i]
    }

    /// Capture from `eye` with camera rotation `rot` (camera frame → world).
    pub fn capture(&self, physics: &Physics, eye: [f32; 3], rot: &UnitQuaternion<f32>) -> DepthImage {
        let range = self.config.range;
        let data = self
            .rays
            .iter()
            .map(|r| {
                let n = r.norm();
                let d = rot * (r / n);
                // Planar depth = hit distance / |ray| because the ray's forward component is 1.
                physics.cast_ray(eye, [d.x, d.y, d.z], range * n).map_or(range, |t| (t / n).min(range))
            })
            .collect();
        DepthImage { width: self.config.width, height: self.config.height, range, data }
    }
}
