//! Restart recovery: a server with `checkpoints.dir` checkpoints its sessions at shutdown, and
//! the next server on the same directory resumes them (same id, owner, durable sequence and
//! trajectory), so a client continues where it was; a damaged checkpoint is skipped, a closed
//! session does not come back.

#![allow(clippy::unwrap_used)] // test helpers unwrap: a panic is the failure report

use std::sync::Arc;

use scout_client::stream::{SessionOptions, StreamOptions, create_session_with, fetch_trajectory, stream_session};
use scout_e2e::{client, small_scene, start, test_config};
use scout_proto::v1;
use scout_server::config::{MappingMode, Profile};
use scout_slam::eval::{Alignment, DEFAULT_MAX_DT_S, absolute_trajectory_error};

fn checkpointed(dir: &std::path::Path) -> scout_server::Config {
    let mut config = test_config();
    config.checkpoints.dir = dir.display().to_string();
    config
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_server_resumes_the_session_where_it_stopped() {
    let dir = tempfile::tempdir().unwrap();
    let source = small_scene("static_xyz", 16, 160, 120);
    let mut options = SessionOptions::profile(Profile::Scout);
    options.pipeline.uncertainty = Some(false);

    let server = start(checkpointed(dir.path())).await;
    let mut first = client(&server).await;
    let session = create_session_with(&mut first, source.as_ref(), "restart", &options).await.unwrap();
    let cut = StreamOptions { stop_after: Some(8), ..StreamOptions::default() };
    let report = stream_session(&first, &session, Arc::clone(&source), &cut, &|_| {}).await.unwrap();
    assert_eq!(report.trajectory.len(), 8);
    let before = report.trajectory;
    let metrics = server.metrics().render();
    for line in metrics.lines().filter(|l| l.starts_with("scout_checkpoint_") && !l.contains("_bucket")) {
        eprintln!("{line}");
    }
    server.shutdown().await.unwrap();
    assert!(dir.path().join(&session).join("manifest.toml").is_file(), "the shutdown left a checkpoint");

    let server = start(checkpointed(dir.path())).await;
    let mut second = client(&server).await;
    let info = second.get_session(v1::GetSessionRequest { session_id: session.clone() }).await.unwrap().into_inner();
    assert_eq!(info.state, v1::SessionState::Active as i32);
    assert_eq!((info.last_durable_sequence, info.frames_tracked), (Some(7), 8));
    assert_eq!((info.name.as_str(), info.width, info.height), ("restart", 160, 120));
    let listed = second.list_sessions(v1::ListSessionsRequest {}).await.unwrap().into_inner().sessions;
    assert_eq!(listed.iter().map(|s| s.id.as_str()).collect::<Vec<_>>(), vec![session.as_str()]);
    let restored = fetch_trajectory(&second, &session).await.unwrap();
    assert_eq!(restored.len(), 8);
    for (a, b) in restored.iter().zip(&before) {
        assert_eq!(a.timestamp_s, b.timestamp_s);
        let moved = (a.world_from_camera.translation.vector - b.world_from_camera.translation.vector).norm();
        assert!(moved < 1e-9, "a restored pose moved by {moved} m");
    }

    // The client's resume sends only the frames after the durable one.
    let report =
        stream_session(&second, &session, Arc::clone(&source), &StreamOptions::default(), &|_| {}).await.unwrap();
    assert_eq!(report.updates, 8, "frames 8..16 only");
    let trajectory = fetch_trajectory(&second, &session).await.unwrap();
    let gt = source.ground_truth().unwrap();
    let stamps: Vec<f64> = trajectory.iter().map(|e| e.timestamp_s).collect();
    assert_eq!(stamps, gt.iter().map(|e| e.timestamp_s).collect::<Vec<_>>(), "every frame exactly once, in order");
    let ate = absolute_trajectory_error(&gt, &trajectory, Alignment::Se3, DEFAULT_MAX_DT_S).unwrap();
    // The same frames in one go, in a session of the same server, for comparison.
    let straight = create_session_with(&mut second, source.as_ref(), "straight", &options).await.unwrap();
    let report =
        stream_session(&second, &straight, Arc::clone(&source), &StreamOptions::default(), &|_| {}).await.unwrap();
    let reference = absolute_trajectory_error(&gt, &report.trajectory, Alignment::Se3, DEFAULT_MAX_DT_S).unwrap();
    // A BA session's updates say where the tracker's time went.
    let stages = report.mean_stage_ms.expect("stage times from the BA tracker");
    assert!(stages.total_ms() > 0.0 && stages.keyframe_ms > 0.0, "{stages:?}");
    eprintln!("ATE: {:.4} m after a restart, {:.4} m uninterrupted", ate.rmse_m, reference.rmse_m);
    assert!(ate.rmse_m <= 2.0 * reference.rmse_m + 0.005, "ATE {:.4} m after the restart", ate.rmse_m);
    assert!(ate.rmse_m < 0.02, "ATE {:.4} m after the restart", ate.rmse_m);
    second.close_session(v1::CloseSessionRequest { session_id: straight }).await.unwrap();

    // Closing removes the checkpoint: the session does not come back.
    second.close_session(v1::CloseSessionRequest { session_id: session.clone() }).await.unwrap();
    assert!(!dir.path().join(&session).exists(), "a closed session's checkpoint is removed");
    server.shutdown().await.unwrap();
    let server = start(checkpointed(dir.path())).await;
    assert!(server.manager().is_empty());
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_damaged_checkpoint_is_skipped_and_the_others_resume() {
    let dir = tempfile::tempdir().unwrap();
    let source = small_scene("static_xyz", 4, 80, 60);
    let server = start(checkpointed(dir.path())).await;
    let mut first = client(&server).await;
    let mut sessions = Vec::new();
    for name in ["kept", "damaged", "truncated"] {
        let session = create_session_with(&mut first, source.as_ref(), name, &SessionOptions::default()).await.unwrap();
        stream_session(&first, &session, Arc::clone(&source), &StreamOptions::default(), &|_| {}).await.unwrap();
        sessions.push(session);
    }
    server.shutdown().await.unwrap();

    // Flip a byte in one session's state, cut another's manifest short, and add a stray folder.
    let state = std::fs::read_dir(dir.path().join(&sessions[1]))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.file_name().unwrap().to_string_lossy().starts_with("state-"))
        .unwrap();
    let mut bytes = std::fs::read(&state).unwrap();
    bytes[40] ^= 0xff;
    std::fs::write(&state, bytes).unwrap();
    let manifest = dir.path().join(&sessions[2]).join("manifest.toml");
    let text = std::fs::read_to_string(&manifest).unwrap();
    std::fs::write(&manifest, &text[..text.len() / 2]).unwrap();
    std::fs::create_dir(dir.path().join("not-a-session")).unwrap();

    let server = start(checkpointed(dir.path())).await;
    let mut second = client(&server).await;
    let listed = second.list_sessions(v1::ListSessionsRequest {}).await.unwrap().into_inner().sessions;
    assert_eq!(listed.iter().map(|s| s.id.as_str()).collect::<Vec<_>>(), vec![sessions[0].as_str()]);
    assert_eq!(listed[0].frames_tracked, 4);
    let missing = second.get_session(v1::GetSessionRequest { session_id: sessions[1].clone() }).await.unwrap_err();
    assert_eq!(missing.code(), tonic::Code::NotFound);
    assert!(dir.path().join(&sessions[1]).exists(), "a damaged checkpoint stays on disk for inspection");
    server.shutdown().await.unwrap();
}

fn depth_render(session: &str, camera: &scout_slam::geom::PinholeCamera) -> v1::RenderRequest {
    v1::RenderRequest {
        session_id: session.to_string(),
        world_from_camera: Some(v1::Pose::from(&nalgebra::Isometry3::<f64>::identity())),
        intrinsics: Some(scout_proto::convert::camera_to_proto(camera)),
        width: camera.width,
        height: camera.height,
        outputs: vec![v1::RenderOutput::Depth as i32],
        encoding: v1::ImageEncoding::Raw as i32,
        keyframe: None,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_mapping_session_resumes_with_its_map() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = checkpointed(dir.path());
    config.mapping.enabled = MappingMode::On;
    let source = small_scene("static_xyz", 12, 80, 60);
    let camera = source.camera();
    let server = start(config.clone()).await;
    let mut first = client(&server).await;
    let session = create_session_with(&mut first, source.as_ref(), "mapped", &SessionOptions::profile(Profile::Fast))
        .await
        .unwrap();
    let cut = StreamOptions { stop_after: Some(6), ..StreamOptions::default() };
    stream_session(&first, &session, Arc::clone(&source), &cut, &|_| {}).await.unwrap();
    // Waits behind the keyframes queued for the mapping thread, as the shutdown checkpoint does.
    let before = first.render(depth_render(&session, &camera)).await.unwrap().into_inner();
    server.shutdown().await.unwrap();
    assert!(dir.path().join(&session).join("map.bin").is_file(), "the mapping thread wrote the map at shutdown");

    let server = start(config).await;
    let mut second = client(&server).await;
    let after = second.render(depth_render(&session, &camera)).await.unwrap().into_inner();
    let covered = after.depth.chunks_exact(4).filter(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]) > 0.0).count();
    eprintln!("restored map covers {covered} of {} pixels", camera.width * camera.height);
    assert!(covered > 0, "the restored map is not empty");
    assert_eq!(after.depth, before.depth, "the restored map renders as the saved one did");
    let report =
        stream_session(&second, &session, Arc::clone(&source), &StreamOptions::default(), &|_| {}).await.unwrap();
    assert_eq!((report.updates, report.trajectory.len()), (6, 12));
    server.shutdown().await.unwrap();
}

/// A server that dies without its graceful shutdown (its runtime is dropped mid-session) still
/// resumes every acknowledged frame: the checkpoint of the last keyframe plus the journal.
#[test]
fn a_crashed_server_resumes_from_its_checkpoint_and_journal() {
    let dir = tempfile::tempdir().unwrap();
    let source = small_scene("static_xyz", 12, 80, 60);
    let runtime = || tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let crashed = runtime();
    let session = crashed.block_on(async {
        let server = start(checkpointed(dir.path())).await;
        let mut client = client(&server).await;
        let session =
            create_session_with(&mut client, source.as_ref(), "crash", &SessionOptions::default()).await.unwrap();
        let cut = StreamOptions { stop_after: Some(7), ..StreamOptions::default() };
        let report = stream_session(&client, &session, Arc::clone(&source), &cut, &|_| {}).await.unwrap();
        assert_eq!(report.updates, 7);
        std::mem::forget(server); // no shutdown, no final checkpoint
        session
    });
    crashed.shutdown_background();

    runtime().block_on(async {
        let server = start(checkpointed(dir.path())).await;
        let mut client = client(&server).await;
        let info =
            client.get_session(v1::GetSessionRequest { session_id: session.clone() }).await.unwrap().into_inner();
        assert_eq!((info.last_durable_sequence, info.frames_tracked), (Some(6), 7), "every acknowledged frame is back");
        let report =
            stream_session(&client, &session, Arc::clone(&source), &StreamOptions::default(), &|_| {}).await.unwrap();
        assert_eq!(report.updates, 5);
        let gt = source.ground_truth().unwrap();
        let stamps: Vec<f64> = report.trajectory.iter().map(|e| e.timestamp_s).collect();
        assert_eq!(stamps, gt.iter().map(|e| e.timestamp_s).collect::<Vec<_>>());
        let ate = absolute_trajectory_error(&gt, &report.trajectory, Alignment::Se3, DEFAULT_MAX_DT_S).unwrap();
        eprintln!("ATE after a crash: {:.4} m", ate.rmse_m);
        // 80×60 frames are coarser than the tracker's own 64×48 grid, upsampled to the processing
        // size: 1.9 cm without the motion consensus, 2.5 cm with it (which took a semi-real
        // 7-Scenes walk from 22.3 to 3.2 cm; BENCHMARKS.md, session 9). What this test checks is
        // that the resumed trajectory is whole and tracked, not the tracker's accuracy.
        assert!(ate.rmse_m < 0.03, "ATE {:.4} m after the crash", ate.rmse_m);
        server.shutdown().await.unwrap();
    });
}
