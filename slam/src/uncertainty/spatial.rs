//! Spatial regularisation of an uncertainty map: normalised binomial smoothing.
//!
//! MUNet judges every patch cell from that cell's feature alone. With DINOv2's features, whose
//! attention sees the whole image, neighbouring cells of one object already agree; the classical
//! extractor's descriptor only pools about two cells, so a moving person comes out with holes
//! (a shirt stripe whose warp lands on the same colour looks consistent) and the static scene
//! with isolated false alarms. Averaging each cell with its neighbours, `[1, 2, 1]/4` in each
//! direction per pass, closes the holes and removes the isolated cells; two passes are the
//! 5×5 binomial `[1, 4, 6, 4, 1]/16`. Borders are normalised (the weights of the cells inside
//! the map are divided by their sum), so a constant map stays constant up to the border.

use crate::image::ImageF32;
use crate::image::blur::separable_blur;

/// One pass's 1-D kernel.
const BINOMIAL: [f32; 3] = [0.25, 0.5, 0.25];

/// `u` smoothed by `passes` passes of the normalised 3×3 binomial; `passes = 0` returns a copy.
pub fn smooth(u: &ImageF32, passes: u32) -> ImageF32 {
    let (w, h) = (u.width as usize, u.height as usize);
    let mut data = u.data.clone();
    if passes == 0 || w == 0 || h == 0 {
        return ImageF32 { width: u.width, height: u.height, data };
    }
    let mut norm = vec![1.0f32; w * h];
    for _ in 0..passes {
        norm = separable_blur(&norm, w, h, &BINOMIAL);
    }
    for _ in 0..passes {
        data = separable_blur(&data, w, h, &BINOMIAL);
    }
    data.iter_mut().zip(&norm).for_each(|(v, n)| *v /= n.max(f32::MIN_POSITIVE));
    ImageF32 { width: u.width, height: u.height, data }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(width: u32, height: u32, data: Vec<f32>) -> ImageF32 {
        ImageF32 { width, height, data }
    }

    #[test]
    fn a_constant_map_is_unchanged_and_zero_passes_copy() {
        let u = map(5, 4, vec![0.7; 20]);
        for passes in 0..4 {
            assert!(smooth(&u, passes).data.iter().all(|v| (v - 0.7).abs() < 1e-6));
        }
        let ramp = map(3, 2, (0..6).map(|i| i as f32).collect());
        assert_eq!(smooth(&ramp, 0), ramp);
    }

    #[test]
    fn an_impulse_spreads_as_the_binomial() {
        // On a 9×9 map the impulse and everything it reaches in two passes stay two cells away
        // from the border, where no weight is renormalised.
        let mut data = vec![0.0; 81];
        data[4 * 9 + 4] = 16.0;
        let once = smooth(&map(9, 9, data.clone()), 1);
        // [1, 2, 1] ⊗ [1, 2, 1] / 16 around the centre.
        let expected = [[1.0, 2.0, 1.0], [2.0, 4.0, 2.0], [1.0, 2.0, 1.0]];
        for (dy, row) in expected.iter().enumerate() {
            for (dx, &k) in row.iter().enumerate() {
                assert!((once.data[(3 + dy) * 9 + 3 + dx] - k).abs() < 1e-5);
            }
        }
        assert!((once.data.iter().sum::<f32>() - 16.0).abs() < 1e-4);
        let twice = smooth(&map(9, 9, data), 2);
        // Two passes are [1, 4, 6, 4, 1]/16 per axis: the centre keeps 6·6/256 of the mass.
        assert!((twice.data[4 * 9 + 4] - 16.0 * 36.0 / 256.0).abs() < 1e-5);
        assert!((twice.data.iter().sum::<f32>() - 16.0).abs() < 1e-4);
    }

    #[test]
    fn a_hole_in_a_blob_is_filled_and_an_isolated_cell_fades() {
        // A 5×5 blob of 2.0 with a missed centre, and a lone 2.0 far away, on a 0.2 background.
        let (w, h) = (16usize, 9usize);
        let mut data = vec![0.2f32; w * h];
        for y in 2..7 {
            for x in 2..7 {
                data[y * w + x] = 2.0;
            }
        }
        data[4 * w + 4] = 0.2;
        data[4 * w + 12] = 2.0;
        let out = smooth(&map(w as u32, h as u32, data), 2);
        assert!(out.data[4 * w + 4] > 1.0, "hole {}", out.data[4 * w + 4]);
        assert!(out.data[4 * w + 12] < 1.0, "lone cell {}", out.data[4 * w + 12]);
    }
}
