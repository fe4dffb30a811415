//! Cameras: the student's RGB camera (wgpu offscreen rendering, [`render`]) and the expert's
//! depth camera ([`depth`], rapier ray casts).
//!
//! Camera frame: looks along the body's forward axis (+x), image right is body -y, image up
//! is body +z. Images are row-major, top row first.
//!
//! Why ray casts for depth: the expert's decisions must be bit-identical on every machine so
//! that recorded data sets and golden trajectories reproduce; a GPU depth buffer differs
//! between drivers (and needs a GPU), rapier ray casts with `enhanced-determinism` do not.

pub mod depth;
pub mod render;

use nalgebra::{Matrix4, Point3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Configuration of the student's RGB camera rig.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CameraConfig {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Horizontal field of view in degrees.
    pub hfov_deg: f32,
    /// If set, two recovery cameras yawed left and right by this angle (degrees).
    pub recovery_yaw_deg: Option<f32>,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig { width: 160, height: 120, hfov_deg: 80.0, recovery_yaw_deg: None }
    }
}

impl CameraConfig {
    /// Vertical field of view (radians) for the configured aspect ratio.
    pub fn vfov(&self) -> f32 {
        2.0 * ((self.hfov_deg.to_radians() / 2.0).tan() * self.height as f32 / self.width as f32).atan()
    }

    /// Yaw offsets of the rig's cameras: centre, then left and right if recovery is on.
    pub fn yaw_offsets(&self) -> Vec<f32> {
        match self.recovery_yaw_deg {
            Some(a) => vec![0.0, a.to_radians(), -a.to_radians()],
            None => vec![0.0],
        }
    }

    /// Check the configuration.
    pub fn validate(&self) -> Result<(), String> {
        if self.width == 0 || self.height == 0 || self.width > 4096 || self.height > 4096 {
            return Err(format!("camera resolution {}x{} must be within 1..=4096", self.width, self.height));
        }
        if !(self.hfov_deg > 1.0 && self.hfov_deg < 170.0) {
            return Err(format!("camera hfov {} must be within (1, 170) degrees", self.hfov_deg));
        }
        if let Some(a) = self.recovery_yaw_deg
            && !(a.is_finite() && a.abs() <= 90.0)
        {
            return Err(format!("recovery camera yaw {a} must be within ±90 degrees"));
        }
        Ok(())
    }
}

/// World pose of a camera: eye position and rotation (camera frame → world), where the camera
/// frame is the body frame yawed by `yaw_offset`.
pub fn camera_rotation(body: &UnitQuaternion<f32>, yaw_offset: f32) -> UnitQuaternion<f32> {
    body * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_offset)
}

/// View matrix (world → eye space, OpenGL convention: looking down -z, y up) for a camera at
/// `eye` with rotation `rot` (camera body frame FLU → world).
pub fn view_matrix(eye: [f32; 3], rot: &UnitQuaternion<f32>) -> Matrix4<f32> {
    let fwd = rot * Vector3::x();
    let up = rot * Vector3::z();
    let e = Point3::new(eye[0], eye[1], eye[2]);
    Matrix4::look_at_rh(&e, &(e + fwd), &up)
}

/// Perspective projection for wgpu's clip space (depth in [0, 1]).
pub fn projection(vfov: f32, aspect: f32, near: f32, far: f32) -> Matrix4<f32> {
    let f = 1.0 / (vfov / 2.0).tan();
    let mut m = Matrix4::zeros();
    m[(0, 0)] = f / aspect;
    m[(1, 1)] = f;
    m[(2, 2)] = far / (near - far);
    m[(2, 3)] = near * far / (near - far);
    m[(3, 2)] = -1.0;
    m
}
