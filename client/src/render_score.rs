//! Scoring keyframe renders (`scout score`): each render of a `--render-dir` against the static
//! view of the same frame (what the scene looks like without its movers, which `scout synth`
//! writes), PSNR and SSIM on the static pixels, and PSNR where movers were (a ghost there
//! lowers it) beside what a copy of the input frame scores there (a map without ghosts beats
//! the copy).
//!
//! Files are matched by name: `RENDERS/<t>.png` against `REFERENCE/<t>.png`, with the mask
//! `MASKS/<t>.png` (8-bit, non-zero where a mover is seen) when there is one.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use scout_slam::eval::render_quality::{psnr, ssim};
use scout_slam::image::RgbImage;

/// The mean scores of a folder of renders.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderScores {
    /// Renders scored.
    pub renders: usize,
    /// Mean PSNR on static pixels (all pixels without masks), dB.
    pub psnr_static_db: f64,
    /// Mean SSIM on static pixels.
    pub ssim_static: f64,
    /// Mean PSNR on mover pixels over the renders with at least 20 of them, dB, and how many
    /// renders that was.
    pub psnr_movers_db: Option<(f64, usize)>,
    /// The same for the input frames themselves (a copy of the input scores this there: a map
    /// without ghosts beats it), when input frames were given.
    pub input_copy_movers_db: Option<f64>,
}

fn read_png(path: &Path) -> anyhow::Result<RgbImage> {
    let rgb = image::open(path).with_context(|| format!("cannot read {}", path.display()))?.to_rgb8();
    Ok(RgbImage { width: rgb.width(), height: rgb.height(), data: rgb.into_raw() })
}

fn read_mask(path: &Path, width: u32, height: u32) -> anyhow::Result<Vec<bool>> {
    let gray = image::open(path).with_context(|| format!("cannot read mask {}", path.display()))?.to_luma8();
    if gray.width() != width || gray.height() != height {
        bail!("mask {} is {}x{}, the render is {width}x{height}", path.display(), gray.width(), gray.height());
    }
    Ok(gray.as_raw().iter().map(|v| *v != 0).collect())
}

/// Scores every PNG in `renders` against the same-named file in `reference`, with masks from
/// `masks` when given, and the same-named input frames from `inputs` on the movers when given.
pub fn score_renders(
    renders: &Path,
    reference: &Path,
    masks: Option<&Path>,
    inputs: Option<&Path>,
) -> anyhow::Result<RenderScores> {
    let mut names: Vec<PathBuf> = std::fs::read_dir(renders)
        .with_context(|| format!("cannot list {}", renders.display()))?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "png"))
        .collect();
    names.sort();
    if names.is_empty() {
        bail!("no .png renders in {} (write them with `scout run --render-dir`)", renders.display());
    }
    let (mut ps, mut ss, mut pm, mut pc) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for render_path in &names {
        let Some(name) = render_path.file_name() else { continue };
        let reference_path = reference.join(name);
        if !reference_path.exists() {
            bail!("{} has no reference {}", render_path.display(), reference_path.display());
        }
        let render = read_png(render_path)?;
        let truth = read_png(&reference_path)?;
        if (render.width, render.height) != (truth.width, truth.height) {
            bail!(
                "{} is {}x{}, its reference {}x{}",
                render_path.display(),
                render.width,
                render.height,
                truth.width,
                truth.height
            );
        }
        let movers = match masks.map(|m| m.join(name)).filter(|p| p.exists()) {
            Some(path) => Some(read_mask(&path, render.width, render.height)?),
            None => None,
        };
        let still: Option<Vec<bool>> = movers.as_ref().map(|m| m.iter().map(|v| !v).collect());
        ps.push(psnr(&render, &truth, still.as_deref())?);
        ss.push(ssim(&render, &truth, still.as_deref())?);
        if let Some(m) = movers.filter(|m| m.iter().filter(|v| **v).count() >= 20) {
            pm.push(psnr(&render, &truth, Some(&m))?);
            if let Some(input_path) = inputs.map(|d| d.join(name)).filter(|p| p.exists()) {
                pc.push(psnr(&read_png(&input_path)?, &truth, Some(&m))?);
            }
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    Ok(RenderScores {
        renders: ps.len(),
        psnr_static_db: mean(&ps),
        ssim_static: mean(&ss),
        psnr_movers_db: (!pm.is_empty()).then(|| (mean(&pm), pm.len())),
        input_copy_movers_db: (!pc.is_empty() && pc.len() == pm.len()).then(|| mean(&pc)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_png(path: &Path, w: u32, h: u32, pixel: impl Fn(u32, u32) -> [u8; 3]) {
        let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb(pixel(x, y)));
        img.save(path).unwrap();
    }

    #[test]
    fn a_render_equal_to_its_reference_off_the_movers_scores_high_there_and_low_on_them() {
        let dir = tempfile::tempdir().unwrap();
        let (renders, reference, masks) = (dir.path().join("r"), dir.path().join("s"), dir.path().join("m"));
        for d in [&renders, &reference, &masks] {
            std::fs::create_dir_all(d).unwrap();
        }
        let (w, h) = (24, 16);
        let scene = |x: u32, y: u32| [(x * 10) as u8, (y * 15) as u8, 128];
        write_png(&reference.join("1.png"), w, h, scene);
        // The input shows the mover (black) where the mask is.
        let inputs = dir.path().join("i");
        std::fs::create_dir_all(&inputs).unwrap();
        write_png(&inputs.join("1.png"), w, h, |x, y| if x < 6 { [0, 0, 0] } else { scene(x, y) });
        // The render has a ghost (white) in the left quarter, where the mask marks the mover.
        write_png(&renders.join("1.png"), w, h, |x, y| if x < 6 { [255, 255, 255] } else { scene(x, y) });
        let mask = image::GrayImage::from_fn(w, h, |x, _| image::Luma([if x < 6 { 255 } else { 0 }]));
        mask.save(masks.join("1.png")).unwrap();
        let scores = score_renders(&renders, &reference, Some(&masks), Some(&inputs)).unwrap();
        assert_eq!(scores.renders, 1);
        assert!(scores.psnr_static_db > 60.0, "{scores:?}");
        let (movers, count) = scores.psnr_movers_db.unwrap();
        assert!(movers < 10.0 && count == 1, "{scores:?}");
        let copy = scores.input_copy_movers_db.unwrap();
        assert!(copy.is_finite() && copy != movers, "{scores:?}");
        // Without masks the ghost counts everywhere.
        let unmasked = score_renders(&renders, &reference, None, None).unwrap();
        assert!(unmasked.psnr_static_db < 20.0 && unmasked.psnr_movers_db.is_none(), "{unmasked:?}");
    }

    #[test]
    fn missing_references_and_empty_folders_are_reported() {
        let dir = tempfile::tempdir().unwrap();
        let err = score_renders(dir.path(), dir.path(), None, None).unwrap_err().to_string();
        assert!(err.contains("no .png renders"), "{err}");
        write_png(&dir.path().join("1.png"), 4, 4, |_, _| [0, 0, 0]);
        let other = dir.path().join("elsewhere");
        std::fs::create_dir_all(&other).unwrap();
        let err = score_renders(dir.path(), &other, None, None).unwrap_err().to_string();
        assert!(err.contains("has no reference"), "{err}");
    }
}
