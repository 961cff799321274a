//! Streaming real and generated data through a real server and checking the poses.

#![allow(clippy::unwrap_used)] // test helpers unwrap: a panic is the failure report

use std::sync::Arc;

use scout_client::source::{CameraChoice, FrameSource, TumSource};
use scout_client::stream::{StreamOptions, create_session, stream_session};
use scout_e2e::{client, small_scene, start, test_config, tum_fixture};
use scout_slam::eval::{Alignment, DEFAULT_MAX_DT_S, absolute_trajectory_error};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tum_fixture_streamed_through_grpc_is_within_2cm() {
    let server = start(test_config()).await;
    let mut client = client(&server).await;
    let source: Arc<dyn FrameSource> =
        Arc::new(TumSource::open(&tum_fixture(), &CameraChoice::default(), 5000.0).unwrap());
    let session = create_session(&mut client, source.as_ref(), "fixture").await.unwrap();
    let report =
        stream_session(&client, &session, Arc::clone(&source), &StreamOptions::default(), &|_| {}).await.unwrap();
    assert_eq!(report.trajectory.len(), 9);
    assert_eq!(report.reconnects, 0);
    let gt = source.ground_truth().unwrap();
    let ate = absolute_trajectory_error(&gt, &report.trajectory, Alignment::Se3, DEFAULT_MAX_DT_S).unwrap();
    assert_eq!(ate.matched, 9);
    assert!(ate.rmse_m < 0.02, "ATE {:.4} m on the TUM fixture", ate.rmse_m);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn synthetic_static_sequence_is_within_2cm() {
    let server = start(test_config()).await;
    let mut client = client(&server).await;
    let source = small_scene("static_xyz", 60, 320, 240);
    let session = create_session(&mut client, source.as_ref(), "static").await.unwrap();
    let report =
        stream_session(&client, &session, Arc::clone(&source), &StreamOptions::default(), &|_| {}).await.unwrap();
    assert_eq!(report.trajectory.len(), 60);
    let gt = source.ground_truth().unwrap();
    let ate = absolute_trajectory_error(&gt, &report.trajectory, Alignment::Se3, DEFAULT_MAX_DT_S).unwrap();
    assert!(ate.rmse_m < 0.02, "ATE {:.4} m on static_xyz", ate.rmse_m);
    assert!(report.keyframes >= 2, "a moving camera must create keyframes");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn eight_concurrent_sessions_all_track_identically() {
    let server = start(test_config()).await;
    let source = small_scene("static_xyz", 10, 160, 120);
    let mut tasks = Vec::new();
    for index in 0..8 {
        let mut client = client(&server).await;
        let source = Arc::clone(&source);
        tasks.push(tokio::spawn(async move {
            let session = create_session(&mut client, source.as_ref(), &format!("load {index}")).await.unwrap();
            stream_session(&client, &session, source, &StreamOptions::default(), &|_| {}).await.unwrap()
        }));
    }
    let mut reports = Vec::new();
    for task in tasks {
        reports.push(task.await.unwrap());
    }
    let sessions: std::collections::HashSet<_> = reports.iter().map(|r| r.session_id.clone()).collect();
    assert_eq!(sessions.len(), 8, "every stream has its own session");
    for report in &reports {
        assert_eq!(report.trajectory.len(), 10);
        // Same frames in, same engine: sessions must not leak state into each other.
        assert_eq!(report.trajectory, reports[0].trajectory);
    }
    assert_eq!(server.manager().len(), 8);
    let snapshot = server.scheduler().snapshot();
    assert_eq!(snapshot.waiting, [0, 0, 0]);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn monocular_and_bundle_sessions_track_through_grpc() {
    use scout_client::stream::{SessionOptions, close_session, create_session_with};
    let server = start(test_config()).await;
    let mut client = client(&server).await;
    let source = small_scene("static_xyz", 30, 320, 240);
    let gt = source.ground_truth().unwrap();
    for (monocular, alignment, limit) in [(true, Alignment::Sim3, 0.05), (false, Alignment::Se3, 0.02)] {
        // The default pipeline (SCOUT-SLAM) in both input kinds.
        let options = SessionOptions { monocular, ..SessionOptions::default() };
        let session = create_session_with(&mut client, source.as_ref(), "bundle", &options).await.unwrap();
        let stream = StreamOptions { send_depth: !monocular, ..StreamOptions::default() };
        let report = stream_session(&client, &session, Arc::clone(&source), &stream, &|_| {}).await.unwrap();
        assert_eq!(report.trajectory.len(), 30);
        let refined = close_session(&client, &session).await.unwrap();
        assert_eq!(refined.len(), 30, "CloseSession returns every frame after the final BA");
        let ate = absolute_trajectory_error(&gt, &refined, alignment, DEFAULT_MAX_DT_S).unwrap();
        assert!(ate.rmse_m < limit, "monocular={monocular}: ATE {:.4} m", ate.rmse_m);
    }
    server.shutdown().await.unwrap();
}
