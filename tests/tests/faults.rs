//! Faults inside the engine: a panic in one session's engine job (injected through the test-only
//! `scout_server::fault` hook) leaves that session FAILED, with the reason in GetSession and in
//! WatchSession, while a session beside it tracks to the end.

#![allow(clippy::unwrap_used)] // test helpers unwrap: a panic is the failure report

use std::sync::Arc;

use scout_client::stream::{SessionOptions, StreamOptions, create_session_with, stream_session};
use scout_e2e::{client, small_scene, start, test_config};
use scout_proto::v1;
use scout_server::config::Profile;
use tokio_stream::StreamExt;
use tonic::Code;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panic_in_one_sessions_engine_fails_that_session_only() {
    let server = start(test_config()).await;
    let mut c = client(&server).await;
    let source = small_scene("static_xyz", 10, 80, 60);
    let fast = SessionOptions::profile(Profile::Fast);
    let victim = create_session_with(&mut c, source.as_ref(), "fault-victim", &fast).await.unwrap();
    let bystander = create_session_with(&mut c, source.as_ref(), "fault-bystander", &fast).await.unwrap();
    let mut events =
        c.watch_session(v1::WatchSessionRequest { session_id: victim.clone() }).await.unwrap().into_inner();
    scout_server::fault::panic_on_frame("fault-victim", 4);

    let error = stream_session(&c, &victim, Arc::clone(&source), &StreamOptions::default(), &|_| {})
        .await
        .expect_err("the frame whose engine job panics fails the stream");
    let status = status_of(&error);
    assert_eq!(status.code(), Code::Internal, "{status:?}");

    // WatchSession says so, with the reason.
    let failed = loop {
        let event = events.next().await.expect("events until the failure").unwrap();
        if let Some(v1::session_event::Kind::Failed(failed)) = event.kind {
            break failed;
        }
    };
    assert!(failed.reason.contains("injected fault"), "{}", failed.reason);
    assert_eq!(failed.session.as_ref().unwrap().state(), v1::SessionState::Failed);

    // So does GetSession; the frames before the fault keep their poses.
    let session = c.get_session(v1::GetSessionRequest { session_id: victim.clone() }).await.unwrap().into_inner();
    assert_eq!(session.state(), v1::SessionState::Failed);
    assert!(session.failure.contains("injected fault"), "{}", session.failure);
    assert_eq!(session.frames_tracked, 4);
    let trajectory = c
        .get_trajectory(v1::GetTrajectoryRequest { session_id: victim.clone(), keyframes_only: false })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(trajectory.points.len(), 4);

    // Later frames are refused with the reason, not tracked.
    let refused = stream_session(&c, &victim, Arc::clone(&source), &StreamOptions::default(), &|_| {})
        .await
        .expect_err("a failed session takes no frames");
    let status = status_of(&refused);
    assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");
    assert!(status.message().contains("injected fault"), "{}", status.message());

    // The session beside it tracks every frame.
    let report = stream_session(&c, &bystander, Arc::clone(&source), &StreamOptions::default(), &|_| {}).await.unwrap();
    assert_eq!(report.updates, 10);
    assert_eq!(report.trajectory.len(), 10);
    let other = c.get_session(v1::GetSessionRequest { session_id: bystander.clone() }).await.unwrap().into_inner();
    assert_eq!(other.state(), v1::SessionState::Active);
    assert!(other.failure.is_empty());

    assert_eq!(server.metrics().sessions_failed.get(), 1);
    // A failed session is closed like any other.
    c.close_session(v1::CloseSessionRequest { session_id: victim }).await.unwrap();
    c.close_session(v1::CloseSessionRequest { session_id: bystander }).await.unwrap();
    server.shutdown().await.unwrap();
}

/// The gRPC status behind a client error.
fn status_of(error: &anyhow::Error) -> &tonic::Status {
    error
        .chain()
        .find_map(|e| e.downcast_ref::<tonic::Status>())
        .unwrap_or_else(|| panic!("no gRPC status in {error:#}"))
}
