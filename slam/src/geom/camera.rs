//! The pinhole camera with optional Brown–Conrady distortion (OpenCV's k1 k2 p1 p2 k3).

use nalgebra::{Point2, Point3};

use crate::EngineError;

/// Radial (k1, k2, k3) and tangential (p1, p2) distortion coefficients, OpenCV's order.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Distortion {
    /// Radial coefficient of r².
    pub k1: f64,
    /// Radial coefficient of r⁴.
    pub k2: f64,
    /// First tangential coefficient.
    pub p1: f64,
    /// Second tangential coefficient.
    pub p2: f64,
    /// Radial coefficient of r⁶.
    pub k3: f64,
}

impl Distortion {
    /// True when every coefficient is zero (no distortion).
    pub fn is_zero(&self) -> bool {
        [self.k1, self.k2, self.p1, self.p2, self.k3].iter().all(|c| *c == 0.0)
    }
}

/// A pinhole camera: focal lengths and principal point in pixels, image size, distortion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Lens distortion of the raw images; `None` for rectified input.
    pub distortion: Option<Distortion>,
}

impl PinholeCamera {
    /// Builds a camera without distortion after validating it.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64, width: u32, height: u32) -> Result<Self, EngineError> {
        let camera = Self { fx, fy, cx, cy, width, height, distortion: None };
        camera.validate()?;
        Ok(camera)
    }

    /// Checks that intrinsics are finite and positive and the size is non-zero.
    pub fn validate(&self) -> Result<(), EngineError> {
        let values = [("fx", self.fx), ("fy", self.fy), ("cx", self.cx), ("cy", self.cy)];
        for (name, value) in values {
            if !value.is_finite() {
                return Err(EngineError::InvalidCamera(format!("{name} is {value}, must be finite")));
            }
        }
        if self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(EngineError::InvalidCamera(format!(
                "focal lengths must be positive, got fx={} fy={}",
                self.fx, self.fy
            )));
        }
        if self.width == 0 || self.height == 0 {
            return Err(EngineError::InvalidCamera(format!(
                "image size must be non-zero, got {}x{}",
                self.width, self.height
            )));
        }
        if self.width > 8192 || self.height > 8192 {
            return Err(EngineError::InvalidCamera(format!(
                "image size {}x{} exceeds the 8192x8192 limit",
                self.width, self.height
            )));
        }
        if let Some(d) = &self.distortion {
            for (name, value) in [("k1", d.k1), ("k2", d.k2), ("p1", d.p1), ("p2", d.p2), ("k3", d.k3)] {
                if !value.is_finite() {
                    return Err(EngineError::InvalidCamera(format!("distortion {name} is {value}, must be finite")));
                }
            }
        }
        Ok(())
    }

    /// Projects a camera-frame point to pixel coordinates (ignores distortion); `None` behind the camera.
    pub fn project(&self, point_in_camera: &Point3<f64>) -> Option<Point2<f64>> {
        if point_in_camera.z <= 1e-9 {
            return None;
        }
        let inv_z = 1.0 / point_in_camera.z;
        Some(Point2::new(self.fx * point_in_camera.x * inv_z + self.cx, self.fy * point_in_camera.y * inv_z + self.cy))
    }

    /// Back-projects pixel `(u, v)` at depth `depth_m` to a camera-frame point (ignores distortion).
    pub fn unproject(&self, u: f64, v: f64, depth_m: f64) -> Point3<f64> {
        Point3::new((u - self.cx) / self.fx * depth_m, (v - self.cy) / self.fy * depth_m, depth_m)
    }

    /// The same camera at a resolution scaled by `factor` (e.g. 0.5 for the next pyramid level),
    /// keeping pixel centres at integer coordinates.
    pub fn scaled(&self, factor: f64) -> Self {
        Self {
            fx: self.fx * factor,
            fy: self.fy * factor,
            cx: (self.cx + 0.5) * factor - 0.5,
            cy: (self.cy + 0.5) * factor - 0.5,
            width: ((f64::from(self.width) * factor).round() as u32).max(1),
            height: ((f64::from(self.height) * factor).round() as u32).max(1),
            distortion: self.distortion,
        }
    }
}
