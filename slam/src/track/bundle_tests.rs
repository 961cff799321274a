//! The bundle-adjustment tracker on generated sequences: RGB-D and monocular accuracy, bounded
//! graph memory, and every frame getting a pose.

use super::bundle::{BundleConfig, BundleTracker};
use super::input::InputConfig;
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

fn run(preset: &str, frames: usize, monocular: bool, reduced: bool) -> (f64, f64, usize) {
    let mut synth_config = SynthConfig::preset(preset).unwrap();
    synth_config.frames = frames;
    let synth = Synthesizer::new(synth_config).unwrap();
    let mut tracker = BundleTracker::new(&synth.camera(), config(reduced), monocular).unwrap();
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

#[test]
fn rgbd_static_sequence_is_tracked_to_a_centimetre() {
    let (online, final_ate, keyframes) = run("static_xyz", 40, false, false);
    assert!(keyframes >= 4, "{keyframes} keyframes");
    assert!(online < 0.01 && final_ate < 0.01, "ATE online {online:.4} m, final {final_ate:.4} m");
}

#[test]
fn monocular_static_sequence_is_tracked_up_to_scale() {
    let (_, final_ate, _) = run("static_xyz", 40, true, true);
    assert!(final_ate < 0.03, "Sim(3) ATE {final_ate:.4} m");
}
