//! Tests of the ONNX Runtime path: library resolution, model loading errors, the DINOv2 extractor
//! and the metric depth model, against the tiny models and numpy references that
//! `tools/make_tiny_onnx.py` wrote to `slam/tests/data/onnx/`.
//!
//! Tests that run a model need the runtime library from `ORT_DYLIB_PATH`. Without it they are
//! skipped with a note on stderr, unless `SCOUT_REQUIRE_ORT=1`, which makes them fail: CI sets it
//! so a missing runtime cannot turn into silently passing tests.

use std::path::{Path, PathBuf};
use std::time::Instant;

use super::depth::{MetricDepthConfig, MetricDepthModel, letterbox};
use super::preprocess::{Placement, rgb_to_nchw, sample_valid};
use super::*;
use crate::features::FeatureExtractor;
use crate::features::dinov2::{Dinov2Config, Dinov2Extractor, tokens_to_feature_map};
use crate::image::RgbImage;

/// Channels of the tiny feature models.
const TINY_CHANNELS: usize = 32;
/// The test image's horizontal focal length (pixels at 384×512), as in the numpy reference.
const TEST_FX_PX: f64 = 500.0;

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/onnx").join(name)
}

fn read_f32(name: &str) -> Vec<f32> {
    let bytes = std::fs::read(data(name)).unwrap();
    bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
}

/// The fixed 384×512 test image, the same formula as `test_image()` in `tools/make_tiny_onnx.py`.
fn test_image() -> RgbImage {
    let (width, height) = (512usize, 384usize);
    let mut data = Vec::with_capacity(width * height * 3);
    for y in 0..height {
        for x in 0..width {
            data.push(((x * 7 + y * 3) % 256) as u8);
            data.push(((x * y) % 256) as u8);
            data.push(((x + 2 * y * y) % 256) as u8);
        }
    }
    RgbImage { width: width as u32, height: height as u32, data }
}

/// The runtime configuration for tests that need ONNX Runtime, or `None` (after a note) to skip.
pub(crate) fn ort_config(test: &str) -> Option<OnnxRuntimeConfig> {
    if std::env::var_os(LIBRARY_ENV).is_some_and(|v| !v.is_empty()) {
        // One thread: the CI machine has two cores shared with the build.
        return Some(OnnxRuntimeConfig { library_path: None, intra_threads: 1 });
    }
    if std::env::var("SCOUT_REQUIRE_ORT").as_deref() == Ok("1") {
        panic!(
            "{test}: SCOUT_REQUIRE_ORT=1 but {LIBRARY_ENV} is not set. Install the runtime with \
             `eval \"$(.ci/onnxruntime.sh)\"`, or `pip install onnxruntime==1.31.1` and export {LIBRARY_ENV} \
             to onnxruntime/capi/libonnxruntime.so.1.31.1 inside the installed package"
        );
    }
    eprintln!("skipping {test}: {LIBRARY_ENV} is not set (SCOUT_REQUIRE_ORT=1 makes this a failure)");
    None
}

fn model_error(result: Result<impl std::fmt::Debug, EngineError>) -> String {
    match result {
        Err(EngineError::Model(message)) => message,
        other => panic!("expected EngineError::Model, got {other:?}"),
    }
}

fn assert_unit_cells(map: &crate::features::FeatureMap) {
    for cell in map.data.chunks_exact(map.channels) {
        let norm = cell.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5, "cell norm {norm}");
    }
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

// ---- library resolution (no runtime needed) ----

#[test]
fn onnx_missing_library_names_env_and_config_key() {
    let message = model_error(resolve_library_from(None, None));
    assert!(message.contains("ORT_DYLIB_PATH"), "{message}");
    assert!(message.contains(LIBRARY_CONFIG_KEY), "{message}");
    assert!(message.contains("pip install onnxruntime"), "{message}");
    // An empty variable is the same as none.
    let empty = model_error(resolve_library_from(None, Some("".into())));
    assert!(empty.contains("ORT_DYLIB_PATH") && empty.contains(LIBRARY_CONFIG_KEY), "{empty}");
}

#[test]
fn onnx_configured_library_wins_and_must_exist() {
    let existing = data("tiny_depth.onnx");
    let missing = Path::new("/nonexistent/libonnxruntime.so");
    // The configured path is used even when the environment names another file...
    let chosen = resolve_library_from(Some(&existing), Some("/somewhere/else.so".into())).unwrap();
    assert_eq!(chosen, existing);
    // ...and a configured path that does not exist is an error, not a fall-back to the environment.
    let message = model_error(resolve_library_from(Some(missing), Some(existing.clone().into())));
    assert!(message.contains(LIBRARY_CONFIG_KEY) && message.contains("/nonexistent/libonnxruntime.so"), "{message}");
    let message = model_error(resolve_library_from(None, Some(missing.into())));
    assert!(message.contains("ORT_DYLIB_PATH") && message.contains("/nonexistent/libonnxruntime.so"), "{message}");
    assert_eq!(resolve_library_from(None, Some(existing.clone().into())).unwrap(), existing);
}

#[test]
fn onnx_missing_model_file_is_reported_before_the_runtime() {
    // No runtime is needed to notice a wrong model path, so this holds on any machine.
    let message = model_error(Dinov2Extractor::load(&Dinov2Config::new("/nonexistent/dinov2.onnx")));
    assert!(message.contains("/nonexistent/dinov2.onnx") && message.contains("does not exist"), "{message}");
    let message = model_error(MetricDepthModel::load(&MetricDepthConfig::metric3d("/nonexistent/metric3d.onnx")));
    assert!(message.contains("/nonexistent/metric3d.onnx") && message.contains("does not exist"), "{message}");
}

// ---- pre/post-processing (no runtime needed) ----

#[test]
fn onnx_token_layouts_give_the_same_map() {
    // A 2×3 grid of 2-channel features, as tokens with CLS + 4 registers first and as NCHW.
    let grid: Vec<[f32; 2]> = (0..6).map(|i| [i as f32 + 1.0, 2.0 * i as f32 - 3.0]).collect();
    let mut tokens = vec![9.0; 5 * 2];
    tokens.extend(grid.iter().flatten());
    let tokens = TensorF32::new(vec![1, 11, 2], tokens).unwrap();
    let nchw: Vec<f32> = (0..2).flat_map(|c| grid.iter().map(move |cell| cell[c])).collect();
    let nchw = TensorF32::new(vec![1, 2, 2, 3], nchw).unwrap();
    let a = tokens_to_feature_map(&tokens, (2, 3)).unwrap();
    let b = tokens_to_feature_map(&nchw, (2, 3)).unwrap();
    assert_eq!((a.width, a.height, a.channels), (3, 2, 2));
    assert!(max_abs_diff(&a.data, &b.data) < 1e-7);
    assert_unit_cells(&a);
    // Patch tokens only, or CLS only, are fine too.
    for prefix in [0, 1, 4] {
        let mut data = vec![0.5; prefix * 2];
        data.extend(grid.iter().flatten());
        let t = TensorF32::new(vec![1, 6 + prefix, 2], data).unwrap();
        assert_eq!(tokens_to_feature_map(&t, (2, 3)).unwrap(), a);
    }
    // Three extra tokens, or a grid that does not match, are export mistakes.
    let odd = TensorF32::new(vec![1, 9, 2], vec![0.0; 18]).unwrap();
    assert!(tokens_to_feature_map(&odd, (2, 3)).unwrap_err().contains("[1, 9, 2]"));
    assert!(tokens_to_feature_map(&nchw, (3, 2)).is_err());
}

#[test]
fn onnx_preprocessing_normalises_and_pads() {
    let image = RgbImage { width: 2, height: 1, data: vec![0, 128, 255, 10, 20, 30] };
    // Same size: no interpolation, just ImageNet normalisation.
    let tensor = rgb_to_nchw(&image, 2, 1, Placement::full(2, 1)).unwrap();
    assert_eq!(tensor.shape, vec![1, 3, 1, 2]);
    let expected_r0 = (0.0 - 0.485) / 0.229;
    assert!((tensor.data[0] - expected_r0).abs() < 1e-6);
    assert!((tensor.data[1] - (10.0 / 255.0 - 0.485) / 0.229).abs() < 1e-6);
    assert!((tensor.data[2 * 2] - (1.0 - 0.406) / 0.225).abs() < 1e-6);
    // Placed in a bigger input: the border is zero (the mean colour).
    let padded = rgb_to_nchw(&image, 4, 3, Placement { left: 1, top: 1, width: 2, height: 1 }).unwrap();
    assert_eq!(padded.data[0], 0.0);
    assert!((padded.data[4 + 1] - expected_r0).abs() < 1e-6);
    // A placement outside the input, or a truncated image, is an input error.
    assert!(rgb_to_nchw(&image, 2, 1, Placement { left: 1, top: 0, width: 2, height: 1 }).is_err());
    let short = RgbImage { width: 2, height: 2, data: vec![0; 6] };
    assert!(matches!(rgb_to_nchw(&short, 2, 2, Placement::full(2, 2)), Err(EngineError::InvalidInput(_))));
}

#[test]
fn onnx_letterbox_and_hole_aware_sampling() {
    assert_eq!(letterbox((512, 384), (160, 120), true), Placement { left: 0, top: 0, width: 160, height: 120 });
    assert_eq!(letterbox((640, 360), (1064, 616), true), Placement { left: 0, top: 8, width: 1064, height: 599 });
    assert_eq!(letterbox((640, 360), (1064, 616), false), Placement::full(1064, 616));
    // Half way between 2 and a hole is 2, not 1; all holes stay a hole.
    let map = [2.0, 0.0, f32::NAN, -1.0];
    assert_eq!(sample_valid(&map, 2, 2, 0.5, 0.0), 2.0);
    assert_eq!(sample_valid(&[0.0, f32::INFINITY], 2, 1, 0.5, 0.0), 0.0);
    assert!((sample_valid(&[1.0, 3.0], 2, 1, 0.25, 0.0) - 1.5).abs() < 1e-6);
}

// ---- with ONNX Runtime ----

#[test]
fn onnx_dinov2_tiny_tokens_match_numpy() {
    let Some(runtime) = ort_config("onnx_dinov2_tiny_tokens_match_numpy") else { return };
    let mut config = Dinov2Config::new(data("tiny_vit_tokens.onnx"));
    config.runtime = runtime;
    let mut extractor = Dinov2Extractor::load(&config).unwrap();
    assert_eq!(extractor.name(), "dinov2-onnx");
    assert_eq!(extractor.channels(), TINY_CHANNELS, "channels are read from the model");
    assert_eq!(extractor.input_size(512, 384), (504, 378));
    let image = test_image();
    let start = Instant::now();
    let map = extractor.extract(&image).unwrap();
    eprintln!("tiny DINOv2-contract model, 384x512 -> 27x36: {:.2} ms", start.elapsed().as_secs_f64() * 1e3);
    assert_eq!((map.width, map.height, map.channels), (36, 27, TINY_CHANNELS));
    assert_unit_cells(&map);
    // numpy (float64) vs our float32 pre-processing and ONNX Runtime: unit vectors agree to 1e-4.
    let expected = read_f32("tiny_features_expected.bin");
    let diff = max_abs_diff(&map.data, &expected);
    assert!(diff < 1e-4, "max |diff| {diff}");
}

#[test]
fn onnx_dinov2_tiny_nchw_layout_matches_numpy() {
    let Some(runtime) = ort_config("onnx_dinov2_tiny_nchw_layout_matches_numpy") else { return };
    let mut config = Dinov2Config::new(data("tiny_vit_nchw.onnx"));
    config.runtime = runtime;
    config.output_name = Some("features".into());
    let mut extractor = Dinov2Extractor::load(&config).unwrap();
    let map = extractor.extract(&test_image()).unwrap();
    assert_eq!((map.width, map.height, map.channels), (36, 27, TINY_CHANNELS));
    let diff = max_abs_diff(&map.data, &read_f32("tiny_features_expected.bin"));
    assert!(diff < 1e-4, "max |diff| {diff}");
    // Another size works through the dynamic axes: 100×150 → 98×140 → 7×10 patches.
    let small = RgbImage { width: 150, height: 100, data: vec![77; 150 * 100 * 3] };
    let map = extractor.extract(&small).unwrap();
    assert_eq!((map.width, map.height), (10, 7));
    assert_unit_cells(&map);
}

#[test]
fn onnx_depth_tiny_matches_numpy() {
    let Some(runtime) = ort_config("onnx_depth_tiny_matches_numpy") else { return };
    let mut config = MetricDepthConfig::metric3d(data("tiny_depth.onnx"));
    config.runtime = runtime;
    let mut model = MetricDepthModel::load(&config).unwrap();
    assert_eq!(model.input_size(), (160, 120), "input size is read from the model");
    let image = test_image();
    let start = Instant::now();
    let depth = model.predict(&image, TEST_FX_PX).unwrap();
    eprintln!("tiny depth model, 384x512 via 120x160: {:.2} ms", start.elapsed().as_secs_f64() * 1e3);
    assert_eq!((depth.width, depth.height), (512, 384));
    let sampled: Vec<f32> = (0..384)
        .step_by(8)
        .flat_map(|y| (0..512).step_by(8).map(move |x| (x, y)))
        .map(|(x, y)| depth.at(x, y))
        .collect();
    let expected = read_f32("tiny_depth_expected.bin");
    // Depths are about 0.2 m here; float32 against float64 agrees to 1e-5 m.
    let diff = max_abs_diff(&sampled, &expected);
    assert!(diff < 1e-5, "max |diff| {diff} m");
    assert!(depth.data.iter().all(|d| d.is_finite() && *d > 0.0));
    // Without canonical rescaling the prediction is taken as metres: 1000 / (500 · 160/512) times more.
    let mut raw_config = config.clone();
    raw_config.canonical_focal_px = None;
    let raw = MetricDepthModel::load(&raw_config).unwrap().predict(&image, f64::NAN).unwrap();
    let ratio = raw.at(100, 100) / depth.at(100, 100);
    assert!((ratio - 6.4).abs() < 1e-3, "ratio {ratio}");
    // A canonical focal length needs a usable fx.
    assert!(matches!(model.predict(&image, 0.0), Err(EngineError::InvalidCamera(_))));
}

#[test]
fn onnx_depth_letterboxed_input_covers_the_whole_image() {
    let Some(runtime) = ort_config("onnx_depth_letterboxed_input_covers_the_whole_image") else { return };
    let mut config = MetricDepthConfig::metric3d(data("tiny_depth.onnx"));
    config.runtime = runtime;
    let mut model = MetricDepthModel::load(&config).unwrap();
    // 16:9 into 4:3: padded top and bottom; every output pixel still maps into the image region.
    let image = RgbImage { width: 320, height: 180, data: (0..320 * 180 * 3).map(|i| (i % 251) as u8).collect() };
    let depth = model.predict(&image, 300.0).unwrap();
    assert_eq!((depth.width, depth.height), (320, 180));
    assert!(depth.data.iter().all(|d| d.is_finite() && *d > 0.0));
}

#[test]
fn onnx_corrupt_or_wrong_models_are_model_errors() {
    let Some(runtime) = ort_config("onnx_corrupt_or_wrong_models_are_model_errors") else { return };
    let dir = tempfile::tempdir().unwrap();
    let corrupt = dir.path().join("corrupt.onnx");
    std::fs::write(&corrupt, b"this is not a protobuf model").unwrap();
    let mut config = Dinov2Config::new(&corrupt);
    config.runtime = runtime.clone();
    let message = model_error(Dinov2Extractor::load(&config));
    assert!(message.contains("corrupt.onnx") && message.contains("is it an ONNX file"), "{message}");

    // A model whose input is not an image: the message shows the contract and what it has.
    config.model_path = data("wrong_input.onnx");
    let message = model_error(Dinov2Extractor::load(&config));
    assert!(message.contains("[1, 3, H, W]") && message.contains("`vector` [1, 10]"), "{message}");
    let mut depth_config = MetricDepthConfig::metric3d(data("wrong_input.onnx"));
    depth_config.runtime = runtime.clone();
    assert!(model_error(MetricDepthModel::load(&depth_config)).contains("[1, 3, H, W]"));

    // A dynamic-size depth model needs its input size configured; a named output must exist.
    depth_config.model_path = data("tiny_vit_nchw.onnx");
    assert!(model_error(MetricDepthModel::load(&depth_config)).contains("dynamic input size"));
    config.model_path = data("tiny_vit_nchw.onnx");
    config.output_name = Some("depth".into());
    let message = model_error(Dinov2Extractor::load(&config));
    assert!(message.contains("named `depth`") && message.contains("`features`"), "{message}");

    // The DINOv2 contract fails on a depth map whose grid is not the patch grid.
    let mut depth_as_features = Dinov2Config::new(data("tiny_depth.onnx"));
    depth_as_features.runtime = runtime;
    assert!(model_error(Dinov2Extractor::load(&depth_as_features)).contains("patch"));
}

#[test]
fn onnx_runtime_is_loaded_once_per_process() {
    let Some(runtime) = ort_config("onnx_runtime_is_loaded_once_per_process") else { return };
    let loaded = init_runtime(&runtime).unwrap().to_path_buf();
    // Asking again for the same library (or for none) is fine...
    assert_eq!(init_runtime(&runtime).unwrap(), loaded);
    assert_eq!(
        init_runtime(&OnnxRuntimeConfig { library_path: Some(loaded.clone()), intra_threads: 0 }).unwrap(),
        loaded
    );
    // ...another library is refused with both paths named.
    let other = data("tiny_depth.onnx");
    let message = model_error(init_runtime(&OnnxRuntimeConfig { library_path: Some(other.clone()), intra_threads: 0 }));
    assert!(message.contains("already loaded") && message.contains(&other.display().to_string()), "{message}");
    assert!(message.contains(&loaded.display().to_string()), "{message}");
}

/// Times a real-size model: `SCOUT_ONNX_BENCH_MODEL=/path/to/dinov2.onnx cargo test -p scout-slam
/// --lib onnx_bench -- --ignored --nocapture` (optionally `SCOUT_ONNX_BENCH_THREADS`).
#[test]
#[ignore = "timing; needs SCOUT_ONNX_BENCH_MODEL and ORT_DYLIB_PATH"]
fn onnx_bench_dinov2_model_from_env() {
    let Some(mut runtime) = ort_config("onnx_bench_dinov2_model_from_env") else { return };
    let path = std::env::var_os("SCOUT_ONNX_BENCH_MODEL").expect("set SCOUT_ONNX_BENCH_MODEL");
    runtime.intra_threads = std::env::var("SCOUT_ONNX_BENCH_THREADS").map_or(0, |t| t.parse().unwrap());
    let mut config = Dinov2Config::new(PathBuf::from(path));
    config.runtime = runtime;
    let start = Instant::now();
    let mut extractor = Dinov2Extractor::load(&config).unwrap();
    eprintln!("load + probe: {:.1} ms", start.elapsed().as_secs_f64() * 1e3);
    let image = test_image();
    let mut times = Vec::new();
    for _ in 0..5 {
        let start = Instant::now();
        let map = extractor.extract(&image).unwrap();
        times.push(start.elapsed().as_secs_f64() * 1e3);
        assert_eq!((map.width, map.height), (36, 27));
    }
    eprintln!("extract 384x512 -> 27x36x{}: runs {times:.1?} ms", extractor.channels());
}
