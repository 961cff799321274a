//! Resampling images to the processing size: area-weighted bilinear for intensity and colour,
//! nearest valid sample for depth (depths are never blended across edges).

use super::{DepthImage, ImageF32, RgbImage};

/// Maps output pixel centres to input coordinates for a scale of `input / output` per axis,
/// keeping pixel centres at integer coordinates.
#[inline]
fn source_coordinate(output: usize, input_size: u32, output_size: u32) -> f32 {
    (output as f32 + 0.5) * input_size as f32 / output_size as f32 - 0.5
}

/// Resizes a single-channel image to `width × height`. When shrinking by more than 2× the
/// input is first box-filtered so the result does not alias.
pub fn resize_f32(image: &ImageF32, width: u32, height: u32) -> ImageF32 {
    let mut source = std::borrow::Cow::Borrowed(image);
    while source.width >= 2 * width && source.height >= 2 * height && source.width > 1 && source.height > 1 {
        source = std::borrow::Cow::Owned(super::pyramid::downsample_gray(&source));
    }
    let mut out = ImageF32::zeros(width, height);
    let (sw, sh) = (source.width as usize, source.height as usize);
    // The horizontal taps are the same on every row: computed once.
    let columns: Vec<(usize, usize, f32)> = (0..width as usize)
        .map(|x| {
            let sx = source_coordinate(x, source.width, width).clamp(0.0, (sw - 1) as f32);
            let x0 = (sx.floor() as usize).min(sw.saturating_sub(2));
            (x0, (x0 + 1).min(sw - 1), sx - x0 as f32)
        })
        .collect();
    for (y, out_row) in out.data.chunks_exact_mut(width as usize).enumerate() {
        let sy = source_coordinate(y, source.height, height).clamp(0.0, (sh - 1) as f32);
        let y0 = (sy.floor() as usize).min(sh.saturating_sub(2));
        let y1 = (y0 + 1).min(sh - 1);
        let ay = sy - y0 as f32;
        let (row0, row1) = (&source.data[y0 * sw..(y0 + 1) * sw], &source.data[y1 * sw..(y1 + 1) * sw]);
        for (o, &(x0, x1, ax)) in out_row.iter_mut().zip(&columns) {
            let top = row0[x0] * (1.0 - ax) + row0[x1] * ax;
            let bottom = row1[x0] * (1.0 - ax) + row1[x1] * ax;
            *o = top * (1.0 - ay) + bottom * ay;
        }
    }
    out
}

/// Resizes a depth image by taking, for each output pixel, the nearest input pixel; missing
/// (0) stays missing.
pub fn resize_depth(depth: &DepthImage, width: u32, height: u32) -> DepthImage {
    let mut out = DepthImage::zeros(width, height);
    let (sw, sh) = (depth.width as usize, depth.height as usize);
    for y in 0..height as usize {
        let sy = (source_coordinate(y, depth.height, height).round().max(0.0) as usize).min(sh - 1);
        for x in 0..width as usize {
            let sx = (source_coordinate(x, depth.width, width).round().max(0.0) as usize).min(sw - 1);
            out.data[y * width as usize + x] = depth.at(sx, sy);
        }
    }
    out
}

/// The `width × height` window of `image` whose top-left pixel is `(left, top)`.
pub fn crop(image: &ImageF32, left: u32, top: u32, width: u32, height: u32) -> ImageF32 {
    let mut out = ImageF32::zeros(width, height);
    for y in 0..height as usize {
        let row = (top as usize + y) * image.width as usize + left as usize;
        out.data[y * width as usize..(y + 1) * width as usize].copy_from_slice(&image.data[row..row + width as usize]);
    }
    out
}

/// Resizes and crops a colour image channel by channel with [`resize_f32`] then [`crop`]:
/// the colour twin of the grayscale path, so features see the pixels the tracker sees.
pub fn resize_crop_rgb(image: &RgbImage, width: u32, height: u32, crop_px: u32) -> RgbImage {
    let pixels = image.width as usize * image.height as usize;
    let (out_w, out_h) = (width - 2 * crop_px.min(width / 2), height - 2 * crop_px.min(height / 2));
    let mut out = RgbImage { width: out_w, height: out_h, data: vec![0; out_w as usize * out_h as usize * 3] };
    for channel in 0..3 {
        let plane = ImageF32 {
            width: image.width,
            height: image.height,
            data: (0..pixels).map(|i| f32::from(image.data[i * 3 + channel])).collect(),
        };
        let resized = resize_f32(&plane, width, height);
        let cropped = if crop_px == 0 { resized } else { crop(&resized, crop_px, crop_px, out_w, out_h) };
        for (i, v) in cropped.data.iter().enumerate() {
            out.data[i * 3 + channel] = v.round().clamp(0.0, 255.0) as u8;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(width: u32, height: u32) -> ImageF32 {
        let data = (0..height).flat_map(|y| (0..width).map(move |x| x as f32 + 10.0 * y as f32)).collect();
        ImageF32 { width, height, data }
    }

    #[test]
    fn resizing_a_linear_ramp_stays_linear() {
        // Bilinear resampling reproduces a linear function exactly away from the clamped border.
        let image = ramp(64, 48);
        let out = resize_f32(&image, 40, 30);
        for y in 2..28 {
            for x in 2..38 {
                let sx = source_coordinate(x, 64, 40);
                let sy = source_coordinate(y, 48, 30);
                assert!((out.at(x, y) - (sx + 10.0 * sy)).abs() < 1e-3);
            }
        }
    }

    #[test]
    fn depth_resize_never_invents_values() {
        let mut depth = DepthImage::zeros(8, 8);
        for (i, d) in depth.data.iter_mut().enumerate() {
            *d = if i % 3 == 0 { 0.0 } else { 1.0 + (i % 5) as f32 };
        }
        let out = resize_depth(&depth, 5, 3);
        assert!(out.data.iter().all(|d| depth.data.contains(d)));
    }

    #[test]
    fn crop_takes_the_window() {
        let image = ramp(10, 10);
        let out = crop(&image, 2, 3, 4, 2);
        assert_eq!(out.at(0, 0), image.at(2, 3));
        assert_eq!(out.at(3, 1), image.at(5, 4));
    }
}
