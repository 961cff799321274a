//! Input preparation (docs/DESIGN.md §4.1): undistort, resize and crop each frame to the processing
//! size, with the intrinsics scaled to match, and the 1/8 bundle-adjustment grid camera.

use crate::EngineError;
use crate::geom::PinholeCamera;
use crate::image::resize::{crop, resize_crop_rgb, resize_depth, resize_f32};
use crate::image::undistort::Undistorter;
use crate::image::{DepthImage, ImageF32, RgbImage};

/// The BA grid is 1/8 of the processing resolution, as in DROID-SLAM.
pub const GRID_STRIDE: u32 = 8;

/// Processing size and crop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InputConfig {
    /// Processing height in pixels (a multiple of 8).
    pub height: u32,
    /// Processing width in pixels (a multiple of 8).
    pub width: u32,
    /// Pixels cropped from each side after resizing to `(height + 2 crop) × (width + 2 crop)`
    /// (TUM fr3 recipe: 8).
    pub crop_px: u32,
}

impl Default for InputConfig {
    fn default() -> Self {
        Self { height: 384, width: 512, crop_px: 0 }
    }
}

/// Turns raw frames into processing-size grayscale and depth.
pub struct Preprocessor {
    undistorter: Option<Undistorter>,
    input: PinholeCamera,
    processing: PinholeCamera,
    config: InputConfig,
}

/// One frame at processing resolution.
#[derive(Debug, Clone)]
pub struct PreparedFrame {
    /// Intensity in `[0, 1]`.
    pub gray: ImageF32,
    /// Depth in metres (0 = missing), when the input had depth.
    pub depth: Option<DepthImage>,
    /// Colour at the processing size, when asked for (feature extractors, the mapper).
    pub color: Option<RgbImage>,
}

impl Preprocessor {
    /// Validates the sizes and precomputes the undistortion table when the camera has one.
    pub fn new(input: &PinholeCamera, config: InputConfig) -> Result<Self, EngineError> {
        input.validate()?;
        if config.height == 0
            || config.width == 0
            || !config.height.is_multiple_of(GRID_STRIDE)
            || !config.width.is_multiple_of(GRID_STRIDE)
        {
            return Err(EngineError::InvalidInput(format!(
                "processing size {}x{} must be non-zero multiples of {GRID_STRIDE}",
                config.width, config.height
            )));
        }
        let undistorter = Undistorter::new(input)?;
        let rectified = undistorter.as_ref().map_or(*input, Undistorter::rectified_camera);
        let resized_w = config.width + 2 * config.crop_px;
        let resized_h = config.height + 2 * config.crop_px;
        let sx = f64::from(resized_w) / f64::from(input.width);
        let sy = f64::from(resized_h) / f64::from(input.height);
        let crop = f64::from(config.crop_px);
        let processing = PinholeCamera {
            fx: rectified.fx * sx,
            fy: rectified.fy * sy,
            cx: (rectified.cx + 0.5) * sx - 0.5 - crop,
            cy: (rectified.cy + 0.5) * sy - 0.5 - crop,
            width: config.width,
            height: config.height,
            distortion: None,
        };
        Ok(Self { undistorter, input: *input, processing, config })
    }

    /// The camera of prepared frames.
    pub fn processing_camera(&self) -> PinholeCamera {
        self.processing
    }

    /// The camera of the 1/8 BA grid (pixel centres at integer grid coordinates).
    pub fn grid_camera(&self) -> PinholeCamera {
        self.processing.scaled(1.0 / f64::from(GRID_STRIDE))
    }

    /// The camera raw frames arrive with.
    pub fn input_camera(&self) -> PinholeCamera {
        self.input
    }

    /// Undistorts, resizes and crops one frame, undistorting each image once; `with_color` also
    /// keeps the colour at the processing size.
    pub fn prepare(
        &self,
        color: &RgbImage,
        depth: Option<&DepthImage>,
        with_color: bool,
    ) -> Result<PreparedFrame, EngineError> {
        let rectified = self.rectify(color)?;
        let gray = self.gray(&rectified);
        let processed_color = with_color.then(|| self.color(&rectified));
        let depth = depth.map(|depth| self.prepare_depth(depth)).transpose()?;
        Ok(PreparedFrame { gray, depth, color: processed_color })
    }

    /// The colour image undistorted (borrowed as it is when the camera has no distortion): what
    /// [`Self::gray`] and [`Self::color`] take, so a frame is undistorted once.
    pub fn rectify<'a>(&self, color: &'a RgbImage) -> Result<std::borrow::Cow<'a, RgbImage>, EngineError> {
        match &self.undistorter {
            Some(u) => Ok(std::borrow::Cow::Owned(u.undistort_rgb(color)?)),
            None => Ok(std::borrow::Cow::Borrowed(color)),
        }
    }

    /// The intensity of a [`Self::rectify`]d colour image at the processing size.
    pub fn gray(&self, rectified: &RgbImage) -> ImageF32 {
        let (resized_w, resized_h) = self.resized_size();
        self.crop(resize_f32(&rectified.to_gray(), resized_w, resized_h))
    }

    /// A [`Self::rectify`]d colour image at the processing size.
    pub fn color(&self, rectified: &RgbImage) -> RgbImage {
        let (resized_w, resized_h) = self.resized_size();
        resize_crop_rgb(rectified, resized_w, resized_h, self.config.crop_px)
    }

    /// The size frames are resized to before cropping.
    fn resized_size(&self) -> (u32, u32) {
        (self.config.width + 2 * self.config.crop_px, self.config.height + 2 * self.config.crop_px)
    }

    /// Undistorts, resizes and crops a depth image alone.
    pub fn prepare_depth(&self, depth: &DepthImage) -> Result<DepthImage, EngineError> {
        let (resized_w, resized_h) = self.resized_size();
        let rectified = match &self.undistorter {
            Some(u) => u.undistort_depth(depth)?,
            None => depth.clone(),
        };
        Ok(self.crop(resize_depth(&rectified, resized_w, resized_h)))
    }

    fn crop(&self, image: ImageF32) -> ImageF32 {
        if self.config.crop_px == 0 {
            return image;
        }
        crop(&image, self.config.crop_px, self.config.crop_px, self.config.width, self.config.height)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    #[test]
    fn tum_fr3_recipe_scales_then_crops_the_intrinsics() {
        let camera = PinholeCamera::new(535.4, 539.2, 320.1, 247.6, 640, 480).unwrap();
        let prep = Preprocessor::new(&camera, InputConfig { height: 384, width: 512, crop_px: 8 }).unwrap();
        let p = prep.processing_camera();
        assert!((p.fx - 535.4 * 528.0 / 640.0).abs() < 1e-9);
        assert!((p.fy - 539.2 * 400.0 / 480.0).abs() < 1e-9);
        assert_eq!((p.width, p.height), (512, 384));
        // A point projects to the same place before and after, up to the resize and crop.
        let point = Point3::new(0.3, -0.2, 2.0);
        let raw = camera.project(&point).unwrap();
        let processed = p.project(&point).unwrap();
        assert!(((raw.x + 0.5) * 528.0 / 640.0 - 0.5 - 8.0 - processed.x).abs() < 1e-9);
        assert!(((raw.y + 0.5) * 400.0 / 480.0 - 0.5 - 8.0 - processed.y).abs() < 1e-9);
        let grid = prep.grid_camera();
        assert_eq!((grid.width, grid.height), (64, 48));
    }

    #[test]
    fn frames_come_out_at_the_processing_size() {
        let camera = PinholeCamera::new(500.0, 500.0, 319.5, 239.5, 640, 480).unwrap();
        let prep = Preprocessor::new(&camera, InputConfig::default()).unwrap();
        let color = RgbImage { width: 640, height: 480, data: vec![128; 640 * 480 * 3] };
        let depth = DepthImage { width: 640, height: 480, data: vec![1.5; 640 * 480] };
        let frame = prep.prepare(&color, Some(&depth), true).unwrap();
        assert_eq!(frame.color.as_ref().map(|c| (c.width, c.height)), Some((512, 384)));
        assert_eq!((frame.gray.width, frame.gray.height), (512, 384));
        assert!(frame.depth.unwrap().data.iter().all(|d| *d == 1.5));
        assert!(Preprocessor::new(&camera, InputConfig { height: 100, width: 512, crop_px: 0 }).is_err());
    }
}
