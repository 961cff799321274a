//! FinishSession: the final optimisation without closing. The session stays open, so Render
//! and GetTrajectory see the refined state; frames sent afterwards are tracked; a CloseSession
//! with no frame since the finish returns the finished trajectory. And the client's
//! `scout stream --render-dir` path: one PNG per keyframe, named like its colour file.

#![allow(clippy::unwrap_used)] // test helpers unwrap: a panic is the failure report

use std::sync::Arc;

use scout_client::renders::finish_and_render;
use scout_client::source::{CameraChoice, FrameSource, SynthSource, TumSource};
use scout_client::stream::{SessionOptions, StreamOptions, create_session_with, stream_session};
use scout_e2e::{client, small_scene, start, test_config};
use scout_proto::v1;
use scout_server::config::{MappingMode, Profile};
use scout_slam::image::{ColorEncoding, decode_color};
use scout_synth::SynthConfig;
use tonic::Code;

/// The bundle-adjustment tracker with uniform weights (these tests are about finishing, not
/// uncertainty).
fn bundle() -> SessionOptions {
    let mut options = SessionOptions::profile(Profile::Scout);
    options.pipeline.uncertainty = Some(false);
    options
}

fn mapping_config() -> scout_server::Config {
    let mut config = test_config();
    config.mapping.enabled = MappingMode::On;
    config
}

fn render_request(
    session_id: &str,
    point: &v1::TrajectoryPoint,
    camera: &scout_slam::geom::PinholeCamera,
) -> v1::RenderRequest {
    v1::RenderRequest {
        session_id: session_id.to_string(),
        world_from_camera: point.world_from_camera,
        intrinsics: Some(scout_proto::convert::camera_to_proto(camera)),
        width: camera.width,
        height: camera.height,
        outputs: vec![v1::RenderOutput::Rgb as i32],
        encoding: v1::ImageEncoding::Png as i32,
        keyframe: None,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn finish_refines_keeps_the_session_and_close_does_not_rerun_it() {
    let server = start(mapping_config()).await;
    let mut client = client(&server).await;
    let source = small_scene("static_xyz", 10, 80, 60);
    let camera = source.camera();
    let session = create_session_with(&mut client, source.as_ref(), "finished", &bundle()).await.unwrap();
    let first_part = StreamOptions { stop_after: Some(7), ..StreamOptions::default() };
    stream_session(&client, &session, Arc::clone(&source), &first_part, &|_| {}).await.unwrap();

    let finished =
        client.finish_session(v1::FinishSessionRequest { session_id: session.clone() }).await.unwrap().into_inner();
    let info = finished.session.unwrap();
    assert_eq!(info.state, v1::SessionState::Active as i32, "FinishSession keeps the session open");
    let trajectory = finished.trajectory.unwrap();
    assert_eq!(trajectory.points.len(), 7);
    let stored = client
        .get_trajectory(v1::GetTrajectoryRequest { session_id: session.clone(), keyframes_only: false })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(stored, trajectory, "GetTrajectory serves the refined poses");

    // Render works on the refined map.
    let keyframe = trajectory.points.iter().find(|p| p.is_keyframe).unwrap();
    let render = client.render(render_request(&session, keyframe, &camera)).await.unwrap().into_inner();
    decode_color(&render.rgb, ColorEncoding::Png, camera.width, camera.height).unwrap();

    // Frames after a finish are tracked; the next finish covers them, and a close right after it
    // returns exactly the finished trajectory (the final optimisation does not run again).
    let rest =
        stream_session(&client, &session, Arc::clone(&source), &StreamOptions::default(), &|_| {}).await.unwrap();
    assert_eq!(rest.updates, 3);
    let again =
        client.finish_session(v1::FinishSessionRequest { session_id: session.clone() }).await.unwrap().into_inner();
    let again = again.trajectory.unwrap();
    assert_eq!(again.points.len(), 10);
    let closed =
        client.close_session(v1::CloseSessionRequest { session_id: session.clone() }).await.unwrap().into_inner();
    assert_eq!(closed.trajectory.unwrap(), again);
    assert_eq!(closed.session.unwrap().state, v1::SessionState::Closed as i32);

    let status = client.finish_session(v1::FinishSessionRequest { session_id: session }).await.unwrap_err();
    assert_eq!(status.code(), Code::NotFound);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_render_dir_writes_one_png_per_keyframe() {
    let data = tempfile::tempdir().unwrap();
    let mut config = SynthConfig::preset("static_xyz").unwrap();
    (config.frames, config.width, config.height) = (8, 80, 60);
    let synth = SynthSource::new("static_xyz", config).unwrap();
    scout_synth::write_tum(synth.synthesizer(), data.path(), &mut |_, _| {}).unwrap();
    let tum = Arc::new(TumSource::open(data.path(), &CameraChoice::default(), synth.depth_scale()).unwrap());
    let source: Arc<dyn FrameSource> = tum.clone();
    let renders = tempfile::tempdir().unwrap();
    let dir = renders.path().join("renders");

    // A server that does not map: the error quotes what to change.
    let plain = start(test_config()).await;
    let mut unmapped = client(&plain).await;
    let session = create_session_with(&mut unmapped, source.as_ref(), "unmapped", &bundle()).await.unwrap();
    stream_session(&unmapped, &session, Arc::clone(&source), &StreamOptions::default(), &|_| {}).await.unwrap();
    let error = finish_and_render(&unmapped, &session, &tum, &dir, &|_, _| {}).await.unwrap_err();
    assert!(format!("{error:#}").contains("mapping.enabled"), "{error:#}");
    plain.shutdown().await.unwrap();

    let server = start(mapping_config()).await;
    let mut client = client(&server).await;
    let session = create_session_with(&mut client, source.as_ref(), "rendered", &bundle()).await.unwrap();
    stream_session(&client, &session, Arc::clone(&source), &StreamOptions::default(), &|_| {}).await.unwrap();
    let report = finish_and_render(&client, &session, &tum, &dir, &|_, _| {}).await.unwrap();
    let keyframes = client
        .get_trajectory(v1::GetTrajectoryRequest { session_id: session.clone(), keyframes_only: true })
        .await
        .unwrap()
        .into_inner();
    assert!(!keyframes.points.is_empty());
    assert_eq!(report.written, keyframes.points.len());
    assert_eq!(report.trajectory.len(), 8);
    let mut expected: Vec<String> = keyframes
        .points
        .iter()
        .map(|p| tum.color_path(p.sequence as usize).unwrap().file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    let mut written: Vec<String> =
        std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    expected.sort();
    written.sort();
    assert_eq!(written, expected, "one render per keyframe, named like its colour file");
    for name in &written {
        assert!(name.ends_with(".png"));
        let bytes = std::fs::read(dir.join(name)).unwrap();
        decode_color(&bytes, ColorEncoding::Png, 80, 60).unwrap();
    }
    client.close_session(v1::CloseSessionRequest { session_id: session }).await.unwrap();
    server.shutdown().await.unwrap();
}
