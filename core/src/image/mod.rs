//! Images: frame types, colour/depth decoding, grayscale conversion, pyramids, resizing, undistortion.

pub mod blur;
pub mod decode;
pub mod pyramid;
pub mod resize;
pub mod undistort;

pub use decode::{ColorEncoding, DepthEncoding, decode_color, decode_depth};

/// An 8-bit RGB image, row-major, 3 bytes per pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width * height * 3` bytes, RGB order.
    pub data: Vec<u8>,
}

/// A single-channel `f32` image (grayscale intensity in `[0, 1]`, or any scalar field).
#[derive(Debug, Clone, PartialEq)]
pub struct ImageF32 {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width * height` values, row-major.
    pub data: Vec<f32>,
}

/// A depth image in metres; `0.0` marks a missing measurement.
pub type DepthImage = ImageF32;

impl ImageF32 {
    /// A zero-filled image.
    pub fn zeros(width: u32, height: u32) -> Self {
        Self { width, height, data: vec![0.0; width as usize * height as usize] }
    }

    /// Value at integer pixel `(x, y)`; the caller keeps the coordinates in range.
    #[inline]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width as usize + x]
    }

    /// Bilinear sample at sub-pixel `(x, y)`; `None` outside the image.
    #[inline]
    pub fn sample(&self, x: f32, y: f32) -> Option<f32> {
        let w = self.width as usize;
        let h = self.height as usize;
        if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f32 && y <= (h - 1) as f32) {
            return None;
        }
        let x0 = (x.floor() as usize).min(w.saturating_sub(2));
        let y0 = (y.floor() as usize).min(h.saturating_sub(2));
        let x1 = (x0 + 1).min(w - 1);
        let y1 = (y0 + 1).min(h - 1);
        let ax = x - x0 as f32;
        let ay = y - y0 as f32;
        let top = self.at(x0, y0) * (1.0 - ax) + self.at(x1, y0) * ax;
        let bottom = self.at(x0, y1) * (1.0 - ax) + self.at(x1, y1) * ax;
        Some(top * (1.0 - ay) + bottom * ay)
    }
}

impl RgbImage {
    /// Luma in `[0, 1]` (Rec. 601 weights).
    pub fn to_gray(&self) -> ImageF32 {
        let data = self
            .data
            .chunks_exact(3)
            .map(|p| (0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2])) / 255.0)
            .collect();
        ImageF32 { width: self.width, height: self.height, data }
    }
}
