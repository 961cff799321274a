//! Writing a synthetic sequence to disk in the TUM RGB-D layout, plus masks and static views.

use std::fmt::Write as _;
use std::fs;
use std::path::Path;

use super::{DEPTH_SCALE, Synthesizer};
use crate::SynthError;
use scout_core::image::DepthImage;
use scout_core::image::decode::{encode_png_rgb, encode_png_u16};

/// Writes `synth` to `dir` in the TUM layout, calling `progress(done, total)` after each frame:
///
/// - `rgb/<t>.png`, `depth/<t>.png` (16-bit, metres × 5000, 0 = missing), `rgb.txt`, `depth.txt`,
///   `associations.txt` (`t rgb/<t>.png t depth/<t>.png`), `groundtruth.txt`
///   (`timestamp tx ty tz qx qy qz qw`, exact camera-to-world poses), `calib.txt` (`fx fy cx cy`);
/// - `masks/<t>.png` (8-bit, 255 where a moving object is seen), `static/rgb/<t>.png` and
///   `static/depth/<t>.png` (the view without moving objects).
///
/// `<t>` is the timestamp with six decimals, the same string in file names and lists; depth and
/// colour share timestamps.
pub fn write_tum(synth: &Synthesizer, dir: &Path, progress: &mut dyn FnMut(usize, usize)) -> Result<(), SynthError> {
    for sub in ["rgb", "depth", "masks", "static/rgb", "static/depth"] {
        let path = dir.join(sub);
        fs::create_dir_all(&path).map_err(|e| SynthError::io(&path, e))?;
    }
    let config = synth.config();
    let about = format!(
        "# scout-slam synthetic sequence: {}x{}, {} frames at {} Hz, motion {:?}, dynamic {}, seed {}{}",
        config.width,
        config.height,
        config.frames,
        config.fps,
        config.motion,
        config.dynamic,
        config.seed,
        config.variant_summary()
    );
    let mut rgb_list = format!("# color images\n{about}\n# timestamp filename\n");
    let mut depth_list = format!("# depth maps\n{about}\n# timestamp filename\n");
    let mut associations = String::new();
    let mut ground_truth = format!("# ground truth trajectory\n{about}\n# timestamp tx ty tz qx qy qz qw\n");

    let total = synth.len();
    for index in 0..total {
        let frame = synth.frame(index);
        let stamp = format!("{:.6}", frame.timestamp_s);
        let (w, h) = (frame.color.width, frame.color.height);
        write(dir, &format!("rgb/{stamp}.png"), &encode_png_rgb(&frame.color)?)?;
        write(dir, &format!("depth/{stamp}.png"), &encode_png_u16(w, h, &depth_units(&frame.depth))?)?;
        write(dir, &format!("static/rgb/{stamp}.png"), &encode_png_rgb(&frame.static_color)?)?;
        write(dir, &format!("static/depth/{stamp}.png"), &encode_png_u16(w, h, &depth_units(&frame.static_depth))?)?;
        let mask: Vec<u8> = frame.dynamic_mask.iter().map(|&d| if d { 255 } else { 0 }).collect();
        write(dir, &format!("masks/{stamp}.png"), &encode_png_gray8(w, h, mask)?)?;

        // Writing to a String cannot fail; the results are ignored for that reason.
        let _ = writeln!(rgb_list, "{stamp} rgb/{stamp}.png");
        let _ = writeln!(depth_list, "{stamp} depth/{stamp}.png");
        let _ = writeln!(associations, "{stamp} rgb/{stamp}.png {stamp} depth/{stamp}.png");
        let pose = frame.world_from_camera;
        let t = pose.translation.vector;
        let q = pose.rotation;
        // One hemisphere for the quaternion (qw ≥ 0) so consecutive lines do not flip sign;
        // `{}` prints the shortest decimal that reads back to the same f64: exact poses.
        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
        let _ =
            writeln!(ground_truth, "{stamp} {} {} {} {} {} {} {}", t.x, t.y, t.z, s * q.i, s * q.j, s * q.k, s * q.w);
        progress(index + 1, total);
    }
    let camera = synth.camera();
    write(dir, "rgb.txt", rgb_list.as_bytes())?;
    write(dir, "depth.txt", depth_list.as_bytes())?;
    write(dir, "associations.txt", associations.as_bytes())?;
    write(dir, "groundtruth.txt", ground_truth.as_bytes())?;
    write(dir, "calib.txt", format!("{} {} {} {}\n", camera.fx, camera.fy, camera.cx, camera.cy).as_bytes())?;
    Ok(())
}

fn write(dir: &Path, relative: &str, bytes: &[u8]) -> Result<(), SynthError> {
    let path = dir.join(relative);
    fs::write(&path, bytes).map_err(|e| SynthError::io(&path, e))
}

/// Depth in PNG units (metres × 5000, rounded, saturating at 65535 ≈ 13.1 m).
fn depth_units(depth: &DepthImage) -> Vec<u16> {
    depth.data.iter().map(|&d| (f64::from(d) * DEPTH_SCALE).round().clamp(0.0, f64::from(u16::MAX)) as u16).collect()
}

fn encode_png_gray8(width: u32, height: u32, data: Vec<u8>) -> Result<Vec<u8>, SynthError> {
    let buffer = image::GrayImage::from_raw(width, height, data)
        .ok_or_else(|| SynthError::InvalidInput("mask buffer size does not match its dimensions".into()))?;
    let mut out = Vec::new();
    buffer
        .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .map_err(|e| SynthError::InvalidInput(format!("cannot encode PNG: {e}")))?;
    Ok(out)
}
