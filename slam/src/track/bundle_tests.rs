//! The bundle-adjustment tracker on generated sequences: RGB-D and monocular accuracy, bounded
//! graph memory, and every frame getting a pose.

use super::bundle::{BundleConfig, BundleTracker};
use super::input::InputConfig;
use super::uncertainty::TrackUncertaintyConfig;
use crate::eval::{Alignment, DEFAULT_MAX_DT_S, absolute_trajectory_error};
use crate::io::TrajectoryEntry;
use crate::synth::{SynthConfig, Synthesizer};

/// The paper's constants at the default processing size, or at a reduced one for speed.
fn config(reduced: bool) -> BundleConfig {
    if reduced {
        BundleConfig { input: InputConfig { height: 240, width: 320, crop_px: 0 }, ..BundleConfig::default() }
    } else {
        BundleConfig::default()
    }
}

/// The first `frames` frames of a generated sequence.
fn scene(preset: &str, frames: usize) -> Synthesizer {
    let mut synth_config = SynthConfig::preset(preset).unwrap();
    synth_config.frames = frames;
    Synthesizer::new(synth_config).unwrap()
}

fn run(preset: &str, frames: usize, monocular: bool, reduced: bool) -> (f64, f64, usize) {
    run_with(preset, frames, monocular, config(reduced))
}

fn run_with(preset: &str, frames: usize, monocular: bool, config: BundleConfig) -> (f64, f64, usize) {
    let synth = scene(preset, frames);
    let mut tracker = BundleTracker::new(&synth.camera(), config, monocular).unwrap();
    let mut truth = Vec::new();
    for i in 0..frames {
        let frame = synth.frame(i);
        tracker.track(frame.timestamp_s, &frame.color, Some(&frame.depth)).unwrap();
        truth.push(TrajectoryEntry { timestamp_s: frame.timestamp_s, world_from_camera: frame.world_from_camera });
    }
    let alignment = if monocular { Alignment::Sim3 } else { Alignment::Se3 };
    let ate = |tracker: &BundleTracker| {
        let estimate: Vec<TrajectoryEntry> = tracker
            .trajectory()
            .into_iter()
            .map(|(timestamp_s, world_from_camera, _)| TrajectoryEntry { timestamp_s, world_from_camera })
            .collect();
        assert_eq!(estimate.len(), frames, "every frame has a pose");
        absolute_trajectory_error(&truth, &estimate, alignment, DEFAULT_MAX_DT_S).unwrap().rmse_m
    };
    let online = ate(&tracker);
    tracker.finish().unwrap();
    (online, ate(&tracker), tracker.keyframe_count())
}

/// SE(3)-aligned ATE RMSE (m) of the tracker's trajectory against `truth`.
fn se3_ate(tracker: &BundleTracker, truth: &[TrajectoryEntry]) -> f64 {
    let estimate: Vec<TrajectoryEntry> = tracker
        .trajectory()
        .into_iter()
        .map(|(timestamp_s, world_from_camera, _)| TrajectoryEntry { timestamp_s, world_from_camera })
        .collect();
    absolute_trajectory_error(truth, &estimate, Alignment::Se3, DEFAULT_MAX_DT_S).unwrap().rmse_m
}

#[test]
fn rgbd_static_sequence_is_tracked_to_a_centimetre() {
    let (online, final_ate, keyframes) = run("static_xyz", 40, false, false);
    // The camera moves about 1.5 grid pixels in 40 frames: the forced candidates are redundant.
    assert!(keyframes >= 2, "{keyframes} keyframes");
    assert!(online < 0.01 && final_ate < 0.01, "ATE online {online:.4} m, final {final_ate:.4} m");
}

#[test]
fn monocular_static_sequence_is_tracked_up_to_scale() {
    let (_, final_ate, _) = run("static_xyz", 40, true, true);
    assert!(final_ate < 0.03, "Sim(3) ATE {final_ate:.4} m");
}

#[test]
fn a_bounded_global_window_sweeps_the_whole_graph() {
    // Spans of 3 keyframes: the periodic global BA covers only the newest three, and the final
    // one sweeps the graph in overlapping spans; accuracy must not suffer on a static scene.
    // Forced keyframes are kept, so that this slow camera makes enough of them.
    let config = BundleConfig {
        global_window: 3,
        global_every: 2,
        history_keyframes: 0,
        redundant_forced: false,
        ..config(true)
    };
    let (online, final_ate, keyframes) = run_with("static_xyz", 40, false, config);
    assert!(keyframes > 3, "{keyframes} keyframes: more than one span");
    assert!(online < 0.01 && final_ate < 0.01, "ATE online {online:.4} m, final {final_ate:.4} m");
}

#[test]
fn photometric_refinement_tracks_an_rgbd_sequence() {
    let config = BundleConfig { photometric_refinement: Some(Default::default()), ..config(true) };
    let (online, final_ate, _) = run_with("static_xyz", 40, false, config);
    assert!(online < 0.01 && final_ate < 0.01, "ATE online {online:.4} m, final {final_ate:.4} m");
}

#[test]
fn keyframe_factors_hold_the_poses_that_flat_textures_leave_to_the_depth() {
    // Large flat textures: the patch flow finds almost nothing to measure, the dense aligner's
    // depth term still sees the room's shape. Its keyframe-to-keyframe motions, as factors in
    // BA, must make the trajectory better, and link consecutive kept keyframes.
    let frames = 45;
    // Forced keyframes are kept, so that the 45 frames make several.
    let with = |weight: f64| {
        let refinement = super::bundle::PhotometricRefinement { keyframe_factor_weight: weight, ..Default::default() };
        let config = BundleConfig { photometric_refinement: Some(refinement), redundant_forced: false, ..config(true) };
        let synth = scene("flat_texture_halfsphere", frames);
        let mut tracker = BundleTracker::new(&synth.camera(), config, false).unwrap();
        let mut truth = Vec::new();
        for i in 0..frames {
            let frame = synth.frame(i);
            tracker.track(frame.timestamp_s, &frame.color, Some(&frame.depth)).unwrap();
            truth.push(TrajectoryEntry { timestamp_s: frame.timestamp_s, world_from_camera: frame.world_from_camera });
        }
        tracker.finish().unwrap();
        (se3_ate(&tracker, &truth), tracker.pose_factor_links(), tracker.keyframe_count())
    };
    let (without, no_links, _) = with(0.0);
    let (ate, links, keyframes) = with(super::bundle::DEFAULT_KEYFRAME_FACTOR_WEIGHT);
    assert!(no_links.is_empty(), "weight 0 adds no factors: {no_links:?}");
    assert!(!links.is_empty() && links.iter().all(|&(s, t)| s < t && t < keyframes), "{links:?} of {keyframes}");
    assert!(ate < 0.6 * without, "ATE with keyframe factors {ate:.4} m, without {without:.4} m");
}

#[test]
fn keyframe_factors_are_checkpointed_with_the_window() {
    use crate::io::codec::{Decoder, Encoder};
    let synth = scene("flat_texture_halfsphere", 30);
    let config = || BundleConfig { redundant_forced: false, ..config(true) };
    let mut tracker = BundleTracker::new(&synth.camera(), config(), false).unwrap();
    for i in 0..30 {
        let frame = synth.frame(i);
        tracker.track(frame.timestamp_s, &frame.color, Some(&frame.depth)).unwrap();
    }
    let links = tracker.pose_factor_links();
    assert!(!links.is_empty(), "the refinement made no factor");
    let mut e = Encoder::new(b"TESTSTAT", 1);
    tracker.encode_state(&mut e);
    let state = e.finish();
    let mut restored = BundleTracker::new(&synth.camera(), config(), false).unwrap();
    let mut d = Decoder::new(&state, b"TESTSTAT", 1, "state").unwrap();
    restored
        .restore_state(&mut d, &mut |k| {
            tracker.encode_keyframe(k).ok_or_else(|| crate::EngineError::InvalidInput(format!("no blob {k}")))
        })
        .unwrap();
    let window = tracker.checkpoint_keyframes();
    let in_window: Vec<_> = links.into_iter().filter(|(s, t)| window.contains(s) && window.contains(t)).collect();
    assert_eq!(restored.pose_factor_links(), in_window);
}

#[test]
fn monocular_halfsphere_keeps_its_scale_from_warped_depth() {
    // The camera orbits the scene: a new keyframe's depth initialised from the previous one's
    // (moved into its view) keeps the scale consistent along the orbit.
    let (_, final_ate, _) = run("static_halfsphere", 60, true, true);
    assert!(final_ate < 0.03, "Sim(3) ATE {final_ate:.4} m");
}

#[test]
fn u_track_is_higher_on_moving_people_than_on_the_room() {
    let synth = scene("dynamic_walk", 40);
    // Forced keyframes are kept: the networks train at every keyframe, and the test needs a few.
    let config = BundleConfig { uncertainty: Some(Default::default()), redundant_forced: false, ..config(true) };
    let mut tracker = BundleTracker::new(&synth.camera(), config, false).unwrap();
    let (mut dynamic, mut fixed) = (Vec::new(), Vec::new());
    let mut keyframe_frames = Vec::new();
    for i in 0..40 {
        let frame = synth.frame(i);
        let result = tracker.track(frame.timestamp_s, &frame.color, Some(&frame.depth)).unwrap();
        if let Some(k) = result.keyframe {
            keyframe_frames.push((k, i));
        }
    }
    // The keyframes still in training range have their newest u_track.
    for &(k, i) in keyframe_frames.iter().rev().take(3) {
        let Some(u) = tracker.u_track(k) else { continue };
        let frame = synth.frame(i);
        let (w, h) = (synth.config().width as usize, synth.config().height as usize);
        for (cell, &value) in u.data.iter().enumerate() {
            let (cx, cy) = (cell % u.width as usize, cell / u.width as usize);
            let x = (cx * w + w / 2) / u.width as usize;
            let y = (cy * h + h / 2) / u.height as usize;
            if frame.dynamic_mask[y * w + x] { dynamic.push(value) } else { fixed.push(value) }
        }
    }
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len().max(1) as f32;
    assert!(!dynamic.is_empty() && !fixed.is_empty(), "people and room both in view");
    assert!(mean(&dynamic) > mean(&fixed) + 0.2, "u_track people {:.2}, room {:.2}", mean(&dynamic), mean(&fixed));
}

#[test]
fn old_keyframes_keep_only_their_poses() {
    // A short history: keyframes beyond it drop their depths and edges, and tracking (and every
    // frame's pose) goes on.
    let config = BundleConfig {
        window: 3,
        global_window: 3,
        global_every: 2,
        history_keyframes: 4,
        redundant_forced: false,
        ..config(true)
    };
    let (online, final_ate, keyframes) = run_with("static_xyz", 60, false, config);
    assert!(keyframes > 6, "{keyframes} keyframes: some were forgotten");
    assert!(online < 0.015 && final_ate < 0.015, "ATE online {online:.4} m, final {final_ate:.4} m");
}

#[test]
fn an_occluded_view_coasts_on_the_prediction_without_making_keyframes() {
    // Frames 10–24 are confident nowhere, as when a person fills the view: the tracker keeps
    // the constant-velocity prediction for ten of them, makes no keyframe from them, then
    // tracks what stays visible until the view clears, and re-interpolates the ten.
    let frames = 40;
    let synth = scene("static_xyz", frames);
    let uncertainty = TrackUncertaintyConfig { occluded_below: Some(0.2), ..Default::default() };
    let config = BundleConfig { uncertainty: Some(uncertainty), ..config(true) };
    let mut tracker = BundleTracker::new(&synth.camera(), config, false).unwrap();
    let grid = tracker.grid_camera();
    let cells = (grid.width * grid.height) as usize;
    let occluded = 10..25;
    let blocked = occluded.clone();
    tracker.set_confidence_override(Some(Box::new(move |frame| {
        Some(vec![if blocked.contains(&frame) { 0.01 } else { 1.0 }; cells])
    })));
    let mut truth = Vec::new();
    let mut coasted = Vec::new();
    for i in 0..frames {
        let frame = synth.frame(i);
        let result = tracker.track(frame.timestamp_s, &frame.color, Some(&frame.depth)).unwrap();
        if i > 0 && result.iterations == 0 {
            assert!(result.keyframe.is_none(), "frame {i} coasted into a keyframe");
            coasted.push(i);
        }
        truth.push(TrajectoryEntry { timestamp_s: frame.timestamp_s, world_from_camera: frame.world_from_camera });
    }
    assert_eq!(coasted, (10..20).collect::<Vec<_>>(), "the first ten occluded frames coast, no other");
    tracker.finish().unwrap();
    let ate = se3_ate(&tracker, &truth);
    // Once frame 20 is measured, the coasted frames move from the constant-velocity
    // extrapolation onto the geodesic between frames 9 and 20: 8.1 mm, against 26.4 mm with
    // the extrapolated poses kept (this camera accelerates over that third of a second).
    assert!(ate < 0.015, "ATE {ate:.4} m");
}

#[test]
fn a_still_camera_keeps_its_keyframe_and_forced_candidates_are_removed() {
    // The empty room seen by a camera that only jitters by millimetres: every ninth frame is a
    // forced candidate, BA finds it within the redundancy threshold, and it is removed again
    // until the keyframe is 30 frames old (the candidate at frame 36 is kept); kept every time,
    // they would chain keyframes with no baseline between them.
    let frames = 40;
    let (online, final_ate, keyframes) = run("static_static", frames, false, true);
    assert_eq!(keyframes, 2, "the first keyframe and the one at frame 36");
    assert!(online < 0.01 && final_ate < 0.01, "ATE online {online:.4} m, final {final_ate:.4} m");
    let never_renewed = BundleConfig { max_keyframe_age: 0, ..config(true) };
    let (_, _, alone) = run_with("static_static", frames, false, never_renewed);
    assert_eq!(alone, 1, "without an age limit the first keyframe is the only one");
    let kept = BundleConfig { redundant_forced: false, ..config(true) };
    let (_, _, chained) = run_with("static_static", frames, false, kept);
    assert_eq!(chained, 1 + (frames - 1) / 9, "one forced keyframe every nine frames");
}

#[test]
fn removed_candidates_report_their_u_track() {
    // A still camera watching people: its forced candidates are removed, but each trained the
    // networks, and its result carries the candidate's map.
    let frames = 20;
    let synth = scene("dynamic_static_cam", frames);
    let config = BundleConfig { uncertainty: Some(Default::default()), ..config(true) };
    let mut tracker = BundleTracker::new(&synth.camera(), config, false).unwrap();
    let mut removed_with_map = 0;
    for i in 0..frames {
        let frame = synth.frame(i);
        let result = tracker.track(frame.timestamp_s, &frame.color, Some(&frame.depth)).unwrap();
        if let Some(u) = &result.u_track {
            assert!(u.data.iter().all(|v| v.is_finite() && *v > 0.0), "frame {i}");
            if result.keyframe.is_none() {
                removed_with_map += 1;
            }
        }
    }
    assert_eq!(tracker.keyframe_count(), 1, "the still camera keeps its first keyframe");
    assert_eq!(removed_with_map, 2, "the candidates at frames 9 and 18");
}
